"""``nmes bench api-put``: API-worker CPU time of one chunk PUT, one tree beside another.

One uvicorn process (one worker, PostgreSQL + Redis, a fresh database per tree) for each
source tree: this one, and with ``--baseline-tree PATH`` another checkout (e.g. the main
branch) run with ``PYTHONPATH=PATH``, both on the same schema. Each device is a running run;
the client sends sequential 100-sample PUTs (0.5 s at 200 Hz, as docs/device-api.md's real-time
devices), round robin over ``--devices`` runs, in rounds of ``--puts`` PUTs that alternate
between the servers, so both see the same machine load. A round's figure is the server
process's CPU time (user + system, ``/proc/<pid>/stat``, all its threads) over those PUTs
divided by their count; the result is the median over ``--repeats`` rounds, the ratio of the
medians, and for scale the CPU of one ``GET /healthz`` measured the same way.

Wall-clock of the client is not the point (the machine is shared): CPU per PUT is.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CHUNK_SAMPLES = 100
RATE_HZ = 200
CLOCK_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


@dataclass
class Server:
    """One measured server: its tree, process, devices and figures."""

    name: str
    tree: Path
    db_name: str
    url: str = ""
    proc: subprocess.Popen[bytes] | None = None
    port: int = 0
    devices: list[tuple[str, int]] = field(default_factory=list)
    next_seq: dict[int, int] = field(default_factory=dict)
    put_cpu_ms: list[float] = field(default_factory=list)
    healthz_cpu_ms: list[float] = field(default_factory=list)
    put_wall_ms: list[float] = field(default_factory=list)


def process_cpu_s(pid: int) -> float:
    """User + system CPU time (s) of process ``pid``, every thread (``/proc/<pid>/stat``)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat[stat.rindex(")") + 2:].split()  # the name may hold spaces: skip past it
    utime, stime = int(fields[11]), int(fields[12])
    return (utime + stime) / CLOCK_TICKS_PER_S


def chunk_body(seq: int) -> bytes:
    """The JSON body of chunk ``seq``: 100 samples at 200 Hz, 4 columns."""
    t = [round((seq * CHUNK_SAMPLES + k) / RATE_HZ, 6) for k in range(CHUNK_SAMPLES)]
    return json.dumps({
        "t_s": t,
        "ref_deg": [round(20.0 + 10.0 * ((k % 40) / 40), 4) for k in range(CHUNK_SAMPLES)],
        "angle_deg": [round(19.0 + 0.1 * (k % 17), 4) for k in range(CHUNK_SAMPLES)],
        "pw_us": [float(150 + k % 50) for k in range(CHUNK_SAMPLES)]}).encode()


def _start(server: Server, redis_url: str) -> None:
    """uvicorn (one process) with ``server.tree``'s app, once it answers /healthz."""
    import httpx

    from nmes_cli.demo_cmd import free_port

    server.port = free_port()
    env = {**os.environ, "DATABASE_URL": server.url, "NMES_ENV": "development",
           "REDIS_URL": redis_url, "PYTHONPATH": str(server.tree)}
    server.proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "backend.app:create_app", "--factory", "--host",
         "127.0.0.1", "--port", str(server.port), "--workers", "1", "--log-level", "warning",
         "--no-access-log"], env=env, cwd=server.tree, start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{server.port}/healthz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            time.sleep(0.2)
    raise RuntimeError(f"uvicorn of {server.tree} did not start")


def _round(server: Server, client: Any, n_puts: int) -> None:
    """``n_puts`` sequential PUTs round robin over the server's runs, then as many /healthz."""
    assert server.proc is not None
    base = f"http://127.0.0.1:{server.port}"
    cpu0, wall0 = process_cpu_s(server.proc.pid), time.perf_counter()
    for i in range(n_puts):
        token, run_id = server.devices[i % len(server.devices)]
        seq = server.next_seq[run_id]
        server.next_seq[run_id] = seq + 1
        r = client.put(f"{base}/api/v1/device/runs/{run_id}/chunks/{seq}",
                       content=chunk_body(seq), headers={"Authorization": f"Bearer {token}",
                                                         "Content-Type": "application/json"})
        if r.status_code != 201:
            raise RuntimeError(f"{server.name}: PUT answered {r.status_code}: {r.text[:300]}")
    wall1, cpu1 = time.perf_counter(), process_cpu_s(server.proc.pid)
    for _ in range(n_puts):
        client.get(f"{base}/healthz")
    cpu2 = process_cpu_s(server.proc.pid)
    server.put_cpu_ms.append(1000 * (cpu1 - cpu0) / n_puts)
    server.put_wall_ms.append(1000 * (wall1 - wall0) / n_puts)
    server.healthz_cpu_ms.append(1000 * (cpu2 - cpu1) / n_puts)


def _figures(server: Server) -> dict[str, float]:
    return {"cpu_ms_per_put_median": round(statistics.median(server.put_cpu_ms), 2),
            "cpu_ms_per_put_min": round(min(server.put_cpu_ms), 2),
            "cpu_ms_per_healthz_median": round(statistics.median(server.healthz_cpu_ms), 2),
            "wall_ms_per_put_median": round(statistics.median(server.put_wall_ms), 1)}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Set up one server per tree, measure them in alternating rounds, tear down."""
    import httpx

    from nmes_cli.bench_api import DEFAULT_PG, stop_server
    from nmes_cli.bench_devices import setup
    from nmes_cli.throwaway_db import create_pg_database, drop_pg_database

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    pg = os.environ.get("NMES_BENCH_DATABASE_URL") or os.environ.get(
        "NMES_TEST_DATABASE_URL", DEFAULT_PG)
    redis_url = os.environ.get("NMES_BENCH_REDIS_URL") or os.environ.get(
        "NMES_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
    here = Path(__file__).resolve().parents[1]
    servers = [Server("this", here, "nmes_bench_put")]
    if args.baseline_tree:
        servers.append(Server("baseline", Path(args.baseline_tree).resolve(),
                              "nmes_bench_put_base"))
    chunks_per_run = -(-args.repeats * args.puts // args.devices) + 1
    run_s = chunks_per_run * CHUNK_SAMPLES / RATE_HZ
    load_before = os.getloadavg()
    try:
        for s in servers:
            s.url = create_pg_database(pg, s.db_name)
            s.devices = setup(s.url, args.devices, run_s)
            s.next_seq = {rid: 0 for _, rid in s.devices}
            _start(s, redis_url)
        with httpx.Client(timeout=30) as client:
            for s in servers:  # warm-up: imports, connection pool, prepared statements
                _round(s, client, min(args.puts, 20))
                for figures in (s.put_cpu_ms, s.put_wall_ms, s.healthz_cpu_ms):
                    figures.clear()
            for r in range(args.repeats):
                for s in servers if r % 2 == 0 else servers[::-1]:
                    _round(s, client, args.puts)
    finally:
        for s in servers:
            if s.proc is not None:
                stop_server(s.proc)
            drop_pg_database(pg, s.db_name)
    out: dict[str, Any] = {"puts_per_round": args.puts, "rounds": args.repeats,
                           "devices": args.devices, "samples_per_put": CHUNK_SAMPLES}
    for s in servers:
        out[s.name] = {"tree": str(s.tree), **_figures(s)}
    if len(servers) == 2:
        out["cpu_per_put_baseline_over_this"] = round(
            statistics.median(servers[1].put_cpu_ms) / statistics.median(servers[0].put_cpu_ms),
            2)
    out["load_average_1_5_15_before"] = [round(x, 1) for x in load_before]
    out["load_average_1_5_15_after"] = [round(x, 1) for x in os.getloadavg()]
    return out
