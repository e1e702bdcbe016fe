"""The real stack for the browser tests: API server (uvicorn), Celery worker and a simulated
bridge as subprocesses on a temp SQLite database, plus chromium through Playwright.

Set-up (clinics, users, a device token) goes through the backend's services; everything
else the tests do goes through the browser.
"""

from __future__ import annotations

import datetime as dt
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy.orm import sessionmaker

from backend.db import make_engine
from backend.services import accounts
from nmes_cli.serve_cmd import migrate
from tests.support import free_port
from tests.support.processes import Processes

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]
PASSWORD = "clinic-password-1"
RUN_TIMEOUT_MS = 120_000
STOP_LINE = re.compile(r"^(\S+ \S+) WARNING .*run (\d+): stop requested")


FLOW_BRIDGE_ARGS = ("--max-pw-hold-ms", "250")
"""Bridge options of the stacks whose tests walk a clinical flow (a session's steps), not the
timing rules: a PW held up to 0.25 s (the largest the bridge accepts) without a control
update instead of 0.1 s. In the fresh-clone CI run of 2026-12-22 (main at 015d2c3, also
reproduced at dd9aaf9) the bridge's control loop under SCHED_FIFO stalled once for more
than 100 ms in runs of these tests (deadline_missed with no missed tick counted before it;
not explained yet), so a rho step or a controlled run ended early and the flow could not go
on. The timing rules keep their defaults and their own tests (tests/bridge,
tests/browser/test_runs_under_load.py)."""


@dataclass
class Stack:
    """Server, worker and bridge processes and what the tests need to drive them."""

    tmp: Path
    port: int = field(default_factory=free_port)
    processes: Processes = field(init=False)
    ids: dict[str, int] = field(default_factory=dict)
    tokens: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.processes = Processes(self.tmp)

    @property
    def url(self) -> str:
        """Base URL of the API server."""
        return f"http://127.0.0.1:{self.port}"

    @property
    def db_url(self) -> str:
        """The SQLite database of this stack."""
        return f"sqlite:///{self.tmp / 'nmes.sqlite3'}"

    def env(self) -> dict[str, str]:
        """Environment of the subprocesses (embedded broker and database under ``tmp``)."""
        env = {k: v for k, v in os.environ.items()
               if k not in ("REDIS_URL", "CELERY_BROKER_URL", "DATABASE_URL")}
        env.update(DATABASE_URL=self.db_url, NMES_DATA_DIR=str(self.tmp / "data"),
                   SECRET_KEY="browser-tests", NMES_ENV="development",
                   PYTHONUNBUFFERED="1")
        return env

    def migrate_and_seed(self) -> None:
        """Schema at head; clinics A and B, admin, clinicians of A and B, device of A."""
        migrate(self.db_url)  # as `nmes migrate` does
        engine = make_engine(self.db_url)
        with sessionmaker(engine)() as db:
            a = accounts.create_clinic(db, name="Clinic A")
            b = accounts.create_clinic(db, name="Clinic B")
            admin = accounts.create_user(db, username="admin", password=PASSWORD,
                                         role="platform_admin",
                                         clinic_id=a.id, full_name="Ada Admin")
            clin = accounts.create_user(db, username="clin_a", password=PASSWORD,
                                        role="clinician", clinic_id=a.id,
                                        full_name="Carla Clinician")
            other = accounts.create_user(db, username="clin_b", password=PASSWORD,
                                         role="clinician", clinic_id=b.id,
                                         full_name="Bruno Other")
            device, token = accounts.create_device(db, name="Chair 1 (simulated)",
                                                   clinic_id=a.id)
            db.commit()
            self.ids.update(clinic_a=a.id, clinic_b=b.id, admin=admin.id, clinician=clin.id,
                            other_clinician=other.id, device=device.id)
            self.tokens["device"] = token
        engine.dispose()

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        return self.processes.start(name, args, self.env())

    def start_server(self) -> None:
        """uvicorn on the free port; waits until /healthz answers."""
        self._spawn("server", [sys.executable, "-m", "uvicorn", "backend.app:create_app",
                               "--factory", "--host", "127.0.0.1", "--port", str(self.port),
                               "--log-level", "warning"])
        self.processes.wait_http("server", f"{self.url}/healthz", timeout_s=30)

    def start_bridge(self, *, preset: str = "sci", seed: int = 3,
                     extra_args: tuple[str, ...] = ()) -> None:
        """The simulated bridge (``nmes bridge --simulated``) with the device's token
        (``extra_args``: more options of ``nmes bridge``, e.g. a narrower safe range)."""
        self._spawn("bridge", [sys.executable, "-m", "nmes_cli.main", "bridge", "--backend",
                               self.url, "--token", self.tokens["device"], "--simulated",
                               preset, "--seed", str(seed), "--journal",
                               str(self.tmp / "bridge-journal.sqlite3"), *extra_args])
        # the safety rules at their defaults (docs/bridge.md): late ticks on this machine,
        # shared by chromium, the server and the worker, must not stop a run

    def start_worker(self) -> None:
        """``nmes worker`` on the embedded broker."""
        self._spawn("worker", [sys.executable, "-m", "nmes_cli.main", "worker"])

    def log(self, name: str) -> str:
        """What a process wrote so far."""
        return self.processes.log(name)

    def bridge_stop_times(self) -> dict[int, float]:
        """Wall-clock time (epoch s) at which the bridge logged each run's stop request."""
        out = {}
        for line in self.log("bridge").splitlines():
            m = STOP_LINE.match(line)
            if m:
                when = dt.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f")
                out[int(m.group(2))] = when.timestamp()  # local time, as logging writes it
        return out

    def stop(self) -> None:
        """Bridge (SIGINT: it drains its uploads), worker, server (SIGTERM); then SIGKILL."""
        self.processes.stop_all(timeout_s=10)


def running_stack(tmp_path_factory: pytest.TempPathFactory, name: str, *,
                  bridge: str | None = None, bridge_args: tuple[str, ...] = (),
                  worker: bool = False) -> Iterator[Stack]:
    """The body of a test module's ``stack`` fixture: a migrated, seeded :class:`Stack` with
    its server, the simulated bridge of preset ``bridge`` (seed 3, more options
    ``bridge_args``; none if ``None``) and ``nmes worker`` if ``worker``; stopped at the end.
    Skips without Debian's chromium."""
    if not Path(CHROMIUM).exists():
        pytest.skip(f"needs Debian's chromium at {CHROMIUM}")
    st = Stack(tmp_path_factory.mktemp(name))
    try:
        st.migrate_and_seed()
        st.start_server()
        if bridge is not None:
            st.start_bridge(preset=bridge, seed=3, extra_args=bridge_args)
        if worker:
            st.start_worker()
        yield st
    finally:
        st.stop()


def new_page(browser: Any, *, width: int = 1280, height: int = 800) -> Any:
    # bypass_csp: Playwright's wait_for_function evaluates its predicate with eval, which the
    # pages' CSP (script-src 'self') forbids; the pages under their CSP are the subject of
    # tests/browser/test_security_browser.py
    ctx = browser.new_context(viewport={"width": width, "height": height}, bypass_csp=True)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.js_errors = errors
    return page


def login(page: Any, stack: Stack, username: str) -> None:
    page.goto(f"{stack.url}/login")
    page.get_by_label("User name").fill(username)
    page.get_by_label("Password").fill(PASSWORD)
    page.keyboard.press("Enter")  # forms work from the keyboard
    page.wait_for_url(re.compile(r".*/patients$"))


def api_client(stack: Stack, username: str) -> httpx.Client:
    """An API client logged in as ``username`` (cookie + CSRF header), for set-up and checks."""
    client = httpx.Client(base_url=stack.url, timeout=30)
    r = client.post("/api/v1/auth/login", json={"username": username, "password": PASSWORD})
    r.raise_for_status()
    client.headers["X-CSRF-Token"] = r.json()["csrf_token"]
    return client


def wait_run_end(page: Any) -> None:
    """Wait until the live run on the page has ended (its metrics are shown)."""
    page.wait_for_selector("#stop-button", state="hidden", timeout=RUN_TIMEOUT_MS)
    page.wait_for_function("document.querySelector('#run-metrics').textContent.length > 0",
                           timeout=30_000)


def confirm_run(page: Any) -> None:
    page.wait_for_selector("#confirm-dialog[open]")
    page.click("#confirm-start")
    page.wait_for_selector("#stop-button", state="visible")


def controlled_session(stack: Stack, *, code: str = "STOP1", condition: str = "sci",
                       pw_upper_us: float | None = None) -> tuple[int, int]:
    """A patient whose session is at the controlled step (set up through the API, quickly;
    ``pw_upper_us``: the session's PW bound, default rho_max)."""
    c = api_client(stack, "clin_a")
    p = c.post("/api/v1/patients", json={"code": code, "condition": condition}).json()
    s = c.post(f"/api/v1/patients/{p['id']}/sessions", json={}).json()
    sid = s["id"]
    c.post(f"/api/v1/sessions/{sid}/setup", json={
        "current_ma": 120, "resting_angle_deg": 0, "device_id": stack.ids["device"]}
    ).raise_for_status()
    c.post(f"/api/v1/sessions/{sid}/motor-point",
           json={"description": "test spot"}).raise_for_status()
    rho: dict[str, float] = {"rho_min_us": 190, "rho_max_us": 330}
    if pw_upper_us is not None:
        rho["pw_upper_us"] = pw_upper_us
    c.post(f"/api/v1/sessions/{sid}/rho", json=rho).raise_for_status()
    run = c.post(f"/api/v1/sessions/{sid}/runs",
                 json={"kind": "identification", "duration_s": 5, "seed": 1}).json()
    c.post(f"/api/v1/runs/{run['id']}/confirm").raise_for_status()
    wait_run_finished(c, run["id"], timeout_s=60)
    c.post(f"/api/v1/sessions/{sid}/identification/complete").raise_for_status()
    c.post(f"/api/v1/sessions/{sid}/tuning/complete",
           json={"allow_without_tuned_gains": True}).raise_for_status()
    return p["id"], sid


def wait_run_finished(client: httpx.Client, run_id: int, *, timeout_s: float) -> None:
    """Poll a run (API) until the bridge has finished it; fail naming it after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while client.get(f"/api/v1/runs/{run_id}").json()["status"] not in ("completed", "stopped"):
        assert time.monotonic() < deadline, f"the bridge did not finish run {run_id}"
        time.sleep(0.3)


SHOTS_ENV = "NMES_UI_SCREENSHOTS"
"""Names the folder of the browser tests' screenshots (else one under pytest's temp dir)."""


class Shots:
    """Numbered full-page screenshots of one test, in ``root / name``."""

    def __init__(self, root: Path, name: str) -> None:
        self.dir = root / name
        self.dir.mkdir(parents=True, exist_ok=True)
        for old in self.dir.glob("*.png"):
            old.unlink()
        self.n = 0

    def __call__(self, page: Any, label: str, *, full_page: bool = True) -> None:
        self.n += 1
        page.screenshot(path=str(self.dir / f"{self.n:02d}_{label}.png"), full_page=full_page)


def launch_browser(playwright: Any) -> Any:
    """Debian's chromium (never a downloaded browser)."""
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
