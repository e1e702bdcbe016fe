"""``nmes bench api --devices N``: N simulated devices at once against one server.

The server: PostgreSQL (a fresh ``nmes_bench_devices`` database on the server of
``NMES_BENCH_DATABASE_URL`` / ``NMES_TEST_DATABASE_URL``), Redis (``NMES_BENCH_REDIS_URL``, else
``NMES_TEST_REDIS_URL``, else db 0 on 127.0.0.1) and uvicorn with ``--workers`` API processes on
loopback. Each device is a running run of its own (its own token) driven as the device API asks
(docs/device-api.md): one commands long poll open at all times, a heartbeat every 5 s naming the
run, a chunk of 0.5 s at 200 Hz (100 samples, 4 columns) every 0.5 s of wall time (real-time
pace; ``--fast``: the next chunk as soon as the last is answered), retries of 5xx / 429 /
network errors (after ``Retry-After`` when the answer has one, as the bridge), then its finish
report. Devices start spread over one chunk period, their heartbeats over one heartbeat
period (a bridge's heartbeat has its own clock, not its run's).

``--kill-api-at-s T`` (with ``--workers`` >= 2) SIGKILLs one API process T s into the runs: the
devices' connections to it break and are reopened to the same address (the supervisor keeps
the listening socket), so the longest gap without a 2xx says whether the other processes carry
its chairs within the bridge's 3 s rule.

Measured: PUT latency (p50, p99, max, of the answered attempts; ``delivery_p99_ms`` from a
chunk's first attempt to its 2xx, retries included), the 503 answers, the longest time any device
went without a 2xx answer (the bridge's default ``link_lost_s`` is 3 s), the devices above 3 s,
and whether every recording is complete (``completed`` with all its samples). Targets for 100
real-time devices: PUT p99 <= 250 ms, no device without a 2xx for 3 s, every recording
complete. The client runs on the same machine (one asyncio process, plain HTTP/1.1 on
connections of each device's own: :class:`Link`): wall-clock, noisy.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import statistics
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CHUNK_S = 0.5
RATE_HZ = 200
HEARTBEAT_S = 5.0
POLL_WAIT_S = 25.0
LINK_LOST_S = 3.0
DEFAULT_RUN_S = 20.0


@dataclass
class DeviceStats:
    """What one simulated device saw."""

    put_ms: list[float] = field(default_factory=list)
    finish_ms: list[float] = field(default_factory=list)
    """Latency of the answered finish reports."""
    delivery_ms: list[float] = field(default_factory=list)
    """From a chunk's first attempt to its 2xx, retries (and their waits) included."""
    shed: int = 0
    """503 answers (load shedding) to any request."""
    unfinished: bool = False
    """The simulation was stopped at its bound (:func:`bound_s`) before every device ended."""
    errors: list[str] = field(default_factory=list)
    last_ok: float = 0.0
    max_gap_s: float = 0.0

    def ok(self) -> None:
        """A 2xx answer arrived now."""
        now = time.monotonic()
        self.max_gap_s = max(self.max_gap_s, now - self.last_ok)
        self.last_ok = now


@dataclass
class Answer:
    """One HTTP answer: status, headers (lower-case names) and body."""

    status_code: int
    headers: dict[str, str]
    body: bytes

    def json(self) -> Any:
        """The body as JSON."""
        return json.loads(self.body)


class Link:
    """One keep-alive HTTP/1.1 connection of a device, used by one task at a time.

    The bench's devices share the server's two cores with it, so their client must cost little:
    httpx cost about 3 ms of CPU per request here (and, with one pool for all devices, grew
    with the number of connections), about as much as the server's PUT. This speaks plain
    HTTP/1.1 over asyncio streams, as a device's firmware would: a request, then an answer
    read by its ``Content-Length`` (or chunked). A connection the server closed is reopened and
    the request sent again, which only the idempotent device API allows.
    """

    def __init__(self, host: str, port: int, timeout_s: float = 60.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._streams: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None = None

    async def request(self, method: str, path: str, headers: dict[str, str],
                      body: bytes = b"") -> Answer:
        """Send one request and read its answer (``TimeoutError``/``OSError`` on failure)."""
        head = [f"{method} {path} HTTP/1.1", f"Host: {self.host}:{self.port}",
                f"Content-Length: {len(body)}", *(f"{k}: {v}" for k, v in headers.items())]
        data = ("\r\n".join(head) + "\r\n\r\n").encode() + body
        for attempt in (0, 1):
            reused = self._streams is not None
            try:
                return await asyncio.wait_for(self._exchange(data), self.timeout_s)
            except (ConnectionError, asyncio.IncompleteReadError):
                self.close()
                if attempt or not reused:  # a fresh connection failed: a real error
                    raise
        raise AssertionError("unreachable")

    async def _exchange(self, data: bytes) -> Answer:
        if self._streams is None:
            self._streams = await asyncio.open_connection(self.host, self.port)
        reader, writer = self._streams
        writer.write(data)
        await writer.drain()
        status_line = await reader.readuntil(b"\r\n")
        if not status_line:
            raise ConnectionResetError("closed by the server")
        status = int(status_line.split(b" ", 2)[1])
        headers: dict[str, str] = {}
        while (line := await reader.readuntil(b"\r\n")) != b"\r\n":
            name, _, value = line.decode("latin-1").partition(":")
            headers[name.strip().lower()] = value.strip()
        if headers.get("transfer-encoding") == "chunked":
            body = b""
            while size := int((await reader.readuntil(b"\r\n")).strip(), 16):
                body += (await reader.readexactly(size + 2))[:-2]
            await reader.readuntil(b"\r\n")
        else:
            body = await reader.readexactly(int(headers.get("content-length", "0")))
        if headers.get("connection") == "close":
            self.close()
        return Answer(status, headers, body)

    def close(self) -> None:
        """Drop the connection (the next request opens a new one)."""
        if self._streams is not None:
            self._streams[1].close()
            self._streams = None


def chunk_bodies(n_chunks: int) -> list[bytes]:
    """The JSON bodies of chunks 0..n-1 (the same for every device)."""
    per = int(CHUNK_S * RATE_HZ)
    bodies = []
    for seq in range(n_chunks):
        t = [round(seq * CHUNK_S + k / RATE_HZ, 6) for k in range(per)]
        bodies.append(json.dumps({
            "t_s": t, "ref_deg": [round(20.0 + 10.0 * ((k % 40) / 40), 4) for k in range(per)],
            "angle_deg": [round(19.0 + 0.1 * (k % 17), 4) for k in range(per)],
            "pw_us": [float(150 + k % 50) for k in range(per)]}).encode())
    return bodies


def setup(url: str, n_devices: int, run_s: float) -> list[tuple[str, int]]:
    """A clinic, N devices and a running run for each; (token, run id) of every device."""
    from backend.db import make_engine, make_sessionmaker
    from backend.models import Run, utcnow
    from backend.services import accounts, patients
    from nmes_cli.serve_cmd import migrate

    migrate(url)
    engine = make_engine(url)
    with make_sessionmaker(engine)() as db:
        seed = accounts.seed_clinic(db, clinic_name="Bench clinic", admin_username="admin",
                                    admin_password="bench-password",
                                    clinician_username="clin", clinician_password="bench-pw-1")
        patient = patients.create_patient(db, clinic_id=seed.clinic.id,
                                          fields={"code": "B1", "condition": "healthy"})
        out, now = [], utcnow()
        for i in range(n_devices):
            device, token = accounts.create_device(db, name=f"chair {i}",
                                                   clinic_id=seed.clinic.id)
            run = Run(patient_id=patient.id, device_id=device.id, kind="controlled",
                      role="tuned", reference="sine", pw_upper_us=400.0,
                      duration_s=run_s + 5.0, ts_s=1 / RATE_HZ, status="running",
                      claimed_at=now, started_at=now, device_seen_at=now)
            db.add(run)
            db.flush()
            out.append((token, run.id))
        db.commit()
    engine.dispose()
    return out


async def _device(address: tuple[str, int], token: str, run_id: int, bodies: list[bytes],
                  start: float, heartbeat_phase_s: float, fast: bool,
                  stats: DeviceStats) -> None:
    headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
    base = f"/api/v1/device/runs/{run_id}"
    done = asyncio.Event()
    # a connection per concurrent use, as a bridge: the long poll, the heartbeat, the uploads
    poll_link, beat_link, put_link = (Link(*address) for _ in range(3))

    async def poll() -> None:
        while not done.is_set():
            try:
                r = await poll_link.request("GET", f"{base}/commands?wait_s={POLL_WAIT_S:g}",
                                            headers)
                if r.status_code == 200:
                    stats.ok()
                    if r.json()["stop"]:
                        return
                else:
                    stats.errors.append(f"commands {r.status_code}")
                    stats.shed += r.status_code == 503
                    await asyncio.sleep(_retry_delay_s(r, 0.2))
            except Exception as exc:  # a network error: re-issue, as a bridge does
                stats.errors.append(f"commands {type(exc).__name__}")
                await asyncio.sleep(0.2)

    async def heartbeat() -> None:
        from bridge.service import HEARTBEAT_RETRY_S  # a failed one is sent again as soon

        beat = json.dumps({"state": "running", "run_id": run_id}).encode()
        # a bridge's heartbeat keeps its own clock, not its runs': phases spread over a period
        await asyncio.sleep(heartbeat_phase_s)
        while not done.is_set():
            wait_s = HEARTBEAT_S
            try:
                r = await beat_link.request("POST", "/api/v1/device/heartbeat", headers, beat)
                if r.status_code == 200:
                    stats.ok()
                else:  # as the bridge: again soon, when the answer says (its link rule)
                    stats.errors.append(f"heartbeat {r.status_code}")
                    stats.shed += r.status_code == 503
                    wait_s = _retry_delay_s(r, HEARTBEAT_RETRY_S)
            except Exception as exc:
                stats.errors.append(f"heartbeat {type(exc).__name__}")
                wait_s = HEARTBEAT_RETRY_S
            await asyncio.sleep(wait_s)

    await asyncio.sleep(max(0.0, start - time.monotonic()))
    stats.last_ok = time.monotonic()
    tasks = [asyncio.create_task(poll()), asyncio.create_task(heartbeat())]
    try:
        for seq, body in enumerate(bodies):
            if not fast:
                await asyncio.sleep(max(0.0, start + (seq + 1) * CHUNK_S - time.monotonic()))
            await _upload(put_link, f"{base}/chunks/{seq}", body, headers, stats)
        await _finish(put_link, base, len(bodies), headers, stats)
    finally:
        done.set()
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        for link in (poll_link, beat_link, put_link):
            link.close()


async def _finish(link: Link, base: str, n_chunks: int, headers: dict[str, str],
                  stats: DeviceStats) -> None:
    report = json.dumps({"status": "completed", "n_chunks": n_chunks,
                         "n_samples": n_chunks * int(CHUNK_S * RATE_HZ)}).encode()
    for _ in range(20):
        try:
            t0 = time.perf_counter()
            r = await link.request("POST", base + "/finish", headers, report)
            if r.status_code == 200:
                stats.finish_ms.append((time.perf_counter() - t0) * 1e3)
                stats.ok()
                return
            stats.errors.append(f"finish {r.status_code}")
        except Exception as exc:
            stats.errors.append(f"finish {type(exc).__name__}")
        await asyncio.sleep(0.2)


async def _upload(link: Link, path: str, body: bytes, headers: dict[str, str],
                  stats: DeviceStats) -> None:
    first = time.perf_counter()
    for _ in range(50):
        t0 = time.perf_counter()
        try:
            r = await link.request("PUT", path, headers, body)
        except Exception as exc:  # retried blindly: uploads are idempotent
            stats.errors.append(f"put {type(exc).__name__}")
            await asyncio.sleep(0.1)
            continue
        if r.status_code in (200, 201):
            now = time.perf_counter()
            stats.put_ms.append((now - t0) * 1e3)
            stats.delivery_ms.append((now - first) * 1e3)
            stats.ok()
            return
        stats.errors.append(f"put {r.status_code}")
        stats.shed += r.status_code == 503
        if r.status_code < 500 and r.status_code != 429:
            return
        await asyncio.sleep(_retry_delay_s(r, 0.1))


def _retry_delay_s(r: Any, default_s: float) -> float:
    """The answer's ``Retry-After`` (s) if it has one, else ``default_s`` (as the bridge)."""
    try:
        return max(default_s, float(r.headers.get("retry-after", default_s)))
    except ValueError:
        return default_s


async def simulate(host: str, port: int, devices: list[tuple[str, int]], run_s: float,
                   fast: bool) -> tuple[list[DeviceStats], float]:
    """Drive every device at once, each on connections of its own; their stats and the wall
    time (s)."""
    bodies = chunk_bodies(int(run_s / CHUNK_S))
    rng = random.Random(1)
    stats = [DeviceStats() for _ in devices]
    t0 = time.monotonic() + 1.0
    tasks = [asyncio.create_task(
        _device((host, port), token, rid, bodies, t0 + rng.uniform(0, CHUNK_S),
                rng.uniform(0, HEARTBEAT_S), fast, s))
        for (token, rid), s in zip(devices, stats, strict=True)]
    _, late = await asyncio.wait(tasks, timeout=bound_s(run_s))
    for task in late:  # an overloaded server: stop and report what was seen
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    end = time.monotonic()
    for st in stats:  # the silence at the end counts too
        st.max_gap_s = max(st.max_gap_s, end - st.last_ok) if late else st.max_gap_s
        st.unfinished = bool(late)
    return stats, end - t0


def bound_s(run_s: float) -> float:
    """How long the devices are driven at most (s): four times the run, plus 30 s."""
    return 4 * run_s + 30.0


def recordings_complete(url: str, devices: list[tuple[str, int]], n_samples: int) -> int:
    """How many of the devices' runs are completed with all ``n_samples`` samples."""
    from sqlalchemy import func, select

    from backend.db import make_engine
    from backend.models import Run

    engine = make_engine(url)
    with engine.connect() as conn:
        n = conn.scalar(select(func.count()).select_from(Run).where(
            Run.id.in_([rid for _, rid in devices]), Run.status == "completed",
            Run.n_samples == n_samples))
    engine.dispose()
    return int(n or 0)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Set up, drive ``args.devices`` devices, check the recordings, tear down."""
    from nmes_cli.bench_api import DEFAULT_PG, start_server, stop_server
    from nmes_cli.demo_cmd import free_port
    from nmes_cli.throwaway_db import create_pg_database, drop_pg_database

    # a bounded run (``timeout``) still stops its server and drops its database
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    run_s = float(args.duration_s or DEFAULT_RUN_S)
    pg = os.environ.get("NMES_BENCH_DATABASE_URL") or os.environ.get(
        "NMES_TEST_DATABASE_URL", DEFAULT_PG)
    redis_url = os.environ.get("NMES_BENCH_REDIS_URL") or os.environ.get(
        "NMES_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
    url = create_pg_database(pg, "nmes_bench_devices")
    try:
        devices = setup(url, args.devices, run_s)
        port = free_port()
        proc = start_server(url, port, args.workers, redis_url=redis_url)
        killed: dict[str, Any] = {}
        kill_at_s = float(getattr(args, "kill_api_at_s", 0.0) or 0.0)
        timer = None
        if kill_at_s > 0:
            if args.workers < 2:
                raise SystemExit("nmes bench api: --kill-api-at-s needs --workers 2 or more")
            # the devices' runs start 1 s after the simulation does
            timer = threading.Timer(1.0 + kill_at_s, kill_one_api_process, (proc.pid, killed))
        try:
            load_before, cpu_before = os.getloadavg(), server_cpu_s(proc.pid)
            if timer is not None:
                timer.start()
            stats, wall_s = asyncio.run(simulate("127.0.0.1", port, devices, run_s, args.fast))
            load_after, cpu_after = os.getloadavg(), server_cpu_s(proc.pid)
        finally:
            if timer is not None:
                timer.cancel()
            stop_server(proc)
        n_chunks = int(run_s / CHUNK_S)
        complete = recordings_complete(url, devices, n_chunks * int(CHUNK_S * RATE_HZ))
    finally:
        drop_pg_database(pg, "nmes_bench_devices")
    out = summarise(stats, wall_s, complete=complete, fast=args.fast, workers=args.workers,
                    run_s=run_s, n_chunks=n_chunks)
    out["server_cpu_s"] = {k: round(cpu_after[k] - cpu_before.get(k, 0.0), 2)
                           for k in cpu_after}
    if cpu_after and out["puts_answered"]:
        api_s = out["server_cpu_s"]["api_user"] + out["server_cpu_s"]["api_system"]
        out["api_cpu_ms_per_put"] = round(api_s * 1e3 / out["puts_answered"], 2)
    if kill_at_s > 0:
        out["api_process_killed"] = killed or "none (the runs ended first)"
    out["load_average_1_5_15_before"] = [round(x, 1) for x in load_before]
    out["load_average_1_5_15_after"] = [round(x, 1) for x in load_after]
    return out


def api_processes(supervisor_pid: int) -> list[int]:
    """The API processes of a uvicorn (or ``nmes serve``) started with ``--workers N``: the
    supervisor's children spawned by multiprocessing. Read from /proc (Linux)."""
    try:
        children = Path(f"/proc/{supervisor_pid}/task/{supervisor_pid}/children").read_text()
    except OSError:
        return []
    out = []
    for pid in (int(c) for c in children.split()):
        try:
            if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes():
                out.append(pid)
        except OSError:
            continue  # ended meanwhile
    return out


def kill_one_api_process(supervisor_pid: int, killed: dict[str, Any]) -> None:
    """SIGKILL the first API process of the supervisor (a crash); what was killed when."""
    pids = api_processes(supervisor_pid)
    if pids:
        os.kill(pids[0], signal.SIGKILL)
        killed.update(pid=pids[0], of=len(pids), at_monotonic_s=round(time.monotonic(), 2))


def server_cpu_s(group_id: int) -> dict[str, float]:
    """CPU seconds used so far by the API processes (the process group ``group_id``: uvicorn
    and its workers), user and system apart, and by every PostgreSQL process of the machine
    (its backends serve the bench; one that exited is not counted). Read from /proc: on a
    shared, noisy machine the CPU a run costs is steadier than its latencies. Empty where
    there is no /proc."""
    out = {"api_user": 0.0, "api_system": 0.0, "postgres": 0.0}
    tick_s = 1.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 0.01
    try:
        pids = [p for p in os.listdir("/proc") if p.isdigit()]
    except OSError:
        return {}
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                stat = f.read()
        except OSError:
            continue  # ended meanwhile
        comm = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2:].split()
        # fields[2] is the process group, fields[11] and [12] user and system time (ticks)
        user_s, system_s = int(fields[11]) * tick_s, int(fields[12]) * tick_s
        if int(fields[2]) == group_id:
            out["api_user"] += user_s
            out["api_system"] += system_s
        elif comm.startswith("postgres"):
            out["postgres"] += user_s + system_s
    return out


def _p99(values: list[float]) -> float:
    """The 99th percentile of sorted ``values`` (nan if none)."""
    return values[min(len(values) - 1, int(0.99 * len(values)))] if values else float("nan")


def _median(values: list[float]) -> float | None:
    return round(statistics.median(values), 1) if values else None


def _phase_p99(stats: list[DeviceStats], *, edge: bool) -> float:
    """p99 of the PUTs of each device's first and last chunk (``edge``), or of the others
    (answered in order: a device's n-th answered PUT is its n-th chunk)."""
    picked = sorted(ms for s in stats for i, ms in enumerate(s.put_ms)
                    if (i in (0, len(s.put_ms) - 1)) == edge)
    return round(_p99(picked), 1)


def summarise(stats: list[DeviceStats], wall_s: float, *, complete: int, fast: bool,
              workers: int, run_s: float, n_chunks: int) -> dict[str, Any]:
    """The figures of one simulation."""
    lat = sorted(ms for s in stats for ms in s.put_ms)
    p99 = _p99(lat)
    gaps = [s.max_gap_s for s in stats]
    errors = [e for s in stats for e in s.errors]
    out: dict[str, Any] = {
        "devices": len(stats), "pace": "as fast as possible" if fast else "real time",
        "api_workers": workers, "run_s": run_s, "chunks_per_device": n_chunks,
        "puts_answered": len(lat),
        "put_p50_ms": round(statistics.median(lat), 1) if lat else None,
        "put_p99_ms": round(p99, 1), "put_max_ms": round(lat[-1], 1) if lat else None,
        # where the tail lies: the first and last chunk of every device (all start within
        # one chunk period, so their first uploads and finish reports come at once) vs the rest
        "put_p99_ms_first_last_chunks": _phase_p99(stats, edge=True),
        "put_p99_ms_other_chunks": _phase_p99(stats, edge=False),
        "finish_p50_ms": _median([ms for s in stats for ms in s.finish_ms]),
        "max_gap_without_2xx_s": round(max(gaps), 2),
        "devices_over_3s_without_2xx": sum(g > LINK_LOST_S for g in gaps),
        "recordings_complete": f"{complete}/{len(stats)}",
        "devices_unfinished_at_bound": sum(
            1 for s in stats if s.unfinished and len(s.put_ms) < n_chunks),
        "puts_expected": n_chunks * len(stats),
        "delivery_p99_ms": round(_p99(sorted(ms for s in stats for ms in s.delivery_ms)), 1),
        "answers_503": sum(s.shed for s in stats),
        "errors": len(errors), "error_kinds": sorted(set(errors))[:8],
        "samples_per_s": round(len(lat) * CHUNK_S * RATE_HZ / wall_s),
        "wall_s": round(wall_s, 1),
    }
    if not fast:
        out["targets_met"] = bool(p99 <= 250 and out["devices_over_3s_without_2xx"] == 0
                                  and complete == len(stats))
    return out
