"""``nmes demo``: the whole platform starts, serves the seeded clinic, and Ctrl-C stops it all."""

from __future__ import annotations

import re
import signal
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from nmes_cli.demo_cmd import SEEDED_LINE
from tests.support import free_port
from tests.support.processes import Processes, base_env, nmes

pytestmark = pytest.mark.slow

READY_LINE = re.compile(r"NMES-RISE demo ready at (http://\S+?)/? ")
CREDENTIALS = re.compile(r"^\s+(clinician|admin)\s+: (\S+) / (\S+)$", re.MULTILINE)
START_TIMEOUT_S = 240.0
SEED_TIMEOUT_S = 900.0
"""The histories are simulated behind the served page: minutes on a loaded 2-core machine."""


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:160]
    except OSError:
        return "(gone)"


def _still_alive(pids: list[int], grace_s: float = 10.0) -> dict[int, str]:
    """The processes of ``pids`` alive after ``grace_s``, with their command lines.

    The grace covers helpers that end on their own once the demo has gone, such as
    multiprocessing's resource tracker (it exits when its pipe from the parent closes).
    """
    deadline = time.monotonic() + grace_s
    while True:
        alive = {pid: _cmdline(pid) for pid in pids if _alive(pid)}
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.2)


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _start(processes: Processes, name: str, data_dir: Path, port: int, *,
           sigint_ignored: bool = False) -> tuple[subprocess.Popen[bytes], str]:
    """Start ``nmes demo`` as process ``name`` and wait for its banner; (process, everything it
    printed).

    ``sigint_ignored``: as a shell starts a background job (``make demo &``).
    """
    proc = processes.start(name, nmes("demo", "--data-dir", str(data_dir), "--port", str(port)),
                           base_env(), preexec_fn=_ignore_sigint if sigint_ignored else None)
    return proc, processes.wait_log(name, "Ctrl-C stops", START_TIMEOUT_S)


def _interrupt(proc: subprocess.Popen[bytes]) -> tuple[int, list[int]]:
    """SIGINT the demo as Ctrl-C would; (exit code, children it had)."""
    children = _children(proc.pid)
    proc.send_signal(signal.SIGINT)
    return proc.wait(timeout=90), children


def _login(client: httpx.Client, printed: str, role: str) -> dict[str, str]:
    creds = {r: (u, p) for r, u, p in CREDENTIALS.findall(printed)}
    username, password = creds[role]
    r = client.post("/api/v1/auth/login", json={"username": username, "password": password})
    assert r.status_code == 200, r.text
    return dict(r.json()["user"])


def test_demo_serves_the_seeded_clinic_and_ctrl_c_stops_everything(
        processes: Processes, tmp_path: Path) -> None:
    data_dir, port = tmp_path / "demo", free_port()
    proc, printed = _start(processes, "demo-1", data_dir, port)
    try:
        url = READY_LINE.search(printed)
        assert url is not None, printed
        assert url.group(1) == f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=url.group(1), timeout=30) as client:
            # served at once, while the histories are simulated behind it
            login_page = client.get("/login")
            assert login_page.status_code == 200 and "password" in login_page.text.lower()
            ready = client.get("/readyz")
            assert ready.status_code == 200 and ready.json()["status"] == "ok"
            assert _login(client, printed, "clinician")["role"] == "clinician"
            printed = processes.wait_log("demo-1", SEEDED_LINE, SEED_TIMEOUT_S)
            by_code = {p["code"]: p for p in client.get("/api/v1/patients").json()["items"]}
            assert set(by_code) == {"H1", "H2", "P1", "P2"}
            h1 = by_code["H1"]["id"]
            history = client.get(f"/patients/{h1}/history")
            assert history.status_code == 200
            assert all(f"S{n}" in history.text for n in (1, 2, 3))
            # every past session is closed, with finished controlled runs that have metrics
            sessions = client.get(f"/api/v1/patients/{h1}/sessions").json()
            assert [s["number"] for s in sessions] == [1, 2, 3]
            for s in sessions:
                assert s["state"] == "closed"
                runs = client.get(f"/api/v1/sessions/{s['id']}/runs").json()
                controlled = [r for r in runs if r["kind"] == "controlled"]
                assert len(controlled) == 4
                assert all(r["status"] == "completed" and r["metrics"]["rmse_deg"] > 0
                           for r in controlled)
            # the simulated bridge reaches the API with the token the demo gave it
            _login(client, printed, "admin")
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                devices = client.get("/api/v1/devices").json()
                if devices and devices[0]["last_seen_at"]:
                    break
                time.sleep(0.5)
            assert devices[0]["last_seen_at"], devices
    finally:
        code, children = _interrupt(proc)
    assert code == 0, processes.log("demo-1")
    assert len(children) >= 3, children  # API, worker, bridge
    assert not _still_alive(children)
    # The seeded patients' next-session jobs start right after seeding: a worker still inside
    # one when Ctrl-C comes is killed after its grace (acks_late redelivers the job on the next
    # start, docs/workers.md); the API and the bridge must stop cleanly.
    stopped = re.search(r"stopped: api \(exit 0\), worker \(exit (0|-9)\), bridge \(exit 0\)",
                        processes.log("demo-1"))
    assert stopped is not None, processes.log("demo-1")

    # a second start reuses the data: no new simulation, the same patients; Ctrl-C works
    # even when the demo was started with SIGINT ignored
    proc, printed = _start(processes, "demo-2", data_dir, port, sigint_ignored=True)
    try:
        assert "seeded before" in printed and "being simulated" not in printed
        # the same port: the first demo's connections in TIME_WAIT do not make it taken
        assert "is taken" not in printed, printed
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            _login(client, printed, "clinician")
            assert client.get("/api/v1/patients").json()["total"] == 4
    finally:
        code, _ = _interrupt(proc)
    assert code == 0

