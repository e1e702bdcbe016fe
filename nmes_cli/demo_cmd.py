"""``nmes demo``: the whole platform on this machine, with a demo clinic; ``--offline``: one
simulated session written to an HTML report.

The web demo runs on the embedded default (an SQLite file, Celery's filesystem broker) under
``--data-dir`` (default ``var/demo``): it applies the migrations, seeds the demo clinic on the
first start (an admin, a clinician, a simulated chair and virtual patients whose past sessions
come from the in-silico pipeline, :mod:`backend.services.demo_seed`), queues the preparation of
each patient's next session, then starts the API (``nmes serve``), a worker (``nmes worker``)
and a simulated bridge (``nmes bridge --simulated``) as subprocesses, prints the URL and the
credentials, and watches them. Ctrl-C (or SIGTERM) stops all three: the bridge first (it ends a
run safely and drains its uploads), then the worker, then the API. A later start reuses the
data (seconds); ``--reset`` starts over.

``--offline``: rho tests, the identification run, then controlled runs of both references with
the paper's empirical gains of session 1 and the gains the paper's IGA found for P1 (SCI) or H1
(healthy), each run separated by the paper's 3 min rest; prints the metrics as it goes and
writes a self-contained plotly report. No server, no database.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any

from nmes import paper
from nmes_cli.serve_cmd import tcp_port

READY_TIMEOUT_S = 120.0
SEEDED_LINE = "demo patients seeded"
"""Printed when the histories behind the served login page are stored (tests wait for it)."""
STOP_TIMEOUT_S = {"bridge": 15.0, "worker": 20.0, "api": 10.0}
STOP_SIGNAL = {"bridge": signal.SIGINT, "worker": signal.SIGTERM, "api": signal.SIGINT}
"""The bridge ends a run safely on SIGINT; Celery's warm shutdown is SIGTERM; uvicorn either."""
BROKER_ENV = ("REDIS_URL", "CELERY_BROKER_URL", "CELERY_RESULT_BACKEND")


def register(sub: Any) -> None:
    """Add the ``demo`` subcommand."""
    p = sub.add_parser("demo", help="run the whole platform with a demo clinic (--offline: "
                                    "one simulated session as an HTML report)")
    p.add_argument("--offline", action="store_true",
                   help="no server: simulate one session and write an HTML report")
    web = p.add_argument_group("web demo")
    web.add_argument("--host", default="127.0.0.1", help="bind address (default loopback)")
    web.add_argument("--port", type=tcp_port, default=8000,
                     help="port (default 8000; 0 or a taken one: a free one)")
    web.add_argument("--data-dir", type=Path, default=Path("var/demo"),
                     help="database, broker, journal and logs (default var/demo)")
    web.add_argument("--reset", action="store_true", help="delete --data-dir first")
    off = p.add_argument_group("--offline")
    off.add_argument("--condition", choices=["healthy", "sci"], default="sci")
    off.add_argument("--seed", type=int, default=1, help="which virtual individual")
    off.add_argument("--out", default="reports/demo.html", help="HTML report path")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``nmes demo``: the web demo, or the offline session with ``--offline``."""
    return run_offline(args) if args.offline else run_web(args)


# --- the web demo --------------------------------------------------------------------------------

@dataclass
class Demo:
    """Where the demo keeps its state, and the environment of its processes."""

    data_dir: Path
    host: str
    port: int
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    @property
    def url(self) -> str:
        """Base URL of the API."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{host}:{self.port}"

    @property
    def database_url(self) -> str:
        """The demo's SQLite database."""
        return f"sqlite:///{(self.data_dir / 'nmes.sqlite3').resolve().as_posix()}"

    @property
    def log_dir(self) -> Path:
        """Logs of the subprocesses."""
        return self.data_dir / "logs"

    def secret_key(self) -> str:
        """A random key kept with the data (logins survive a restart of the demo)."""
        path = self.data_dir / "secret_key"
        if not path.exists():
            path.write_text(secrets.token_urlsafe(32))
            path.chmod(0o600)
        return path.read_text().strip()

    def env(self) -> dict[str, str]:
        """The embedded default: no broker URL, the demo's database and data dir."""
        env = {k: v for k, v in os.environ.items() if k not in BROKER_ENV}
        env.update(DATABASE_URL=self.database_url, NMES_DATA_DIR=str(self.data_dir.resolve()),
                   SECRET_KEY=self.secret_key(), NMES_ENV="development", PYTHONUNBUFFERED="1")
        return env

    def spawn(self, name: str, argv: list[str], extra_env: dict[str, str] | None = None
              ) -> subprocess.Popen[bytes]:
        """Start a subprocess in its own session (the demo decides how it stops)."""
        with open(self.log_dir / f"{name}.log", "ab") as log:
            proc = subprocess.Popen(argv, env={**self.env(), **(extra_env or {})},
                                    stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True,
                                    preexec_fn=_die_with_parent)
        self.procs[name] = proc
        return proc

    def stop(self) -> None:
        """Bridge, worker, API: each its stop signal, then SIGKILL after a timeout."""
        for name in ("bridge", "worker", "api"):
            proc = self.procs.get(name)
            if proc is None or proc.poll() is not None:
                continue
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, STOP_SIGNAL[name])
            try:
                proc.wait(timeout=STOP_TIMEOUT_S[name])
            except subprocess.TimeoutExpired:
                print(f"  {name} did not stop in {STOP_TIMEOUT_S[name]:.0f} s: killed")
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()

    def exited(self) -> str | None:
        """The name of a subprocess that ended, if any."""
        return next((n for n, p in self.procs.items() if p.poll() is not None), None)

    def log_tail(self, name: str, n_chars: int = 2000) -> str:
        """The end of a subprocess's log."""
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace")[-n_chars:] if path.exists() else ""


def _die_with_parent() -> None:
    """In the child: SIGTERM when the demo process dies, even by SIGKILL (Linux only)."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def port_free(host: str, port: int) -> bool:
    """Whether ``port`` can be bound on ``host`` as the API server binds it.

    With SO_REUSEADDR, as uvicorn binds: a port that only has connections in TIME_WAIT (the
    demo's own, just stopped) is free; one with a listener is not.
    """
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = "127.0.0.1") -> int:
    """A port the system says is free on ``host`` (default the loopback interface)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _nmes(*args: str) -> list[str]:
    return [sys.executable, "-m", "nmes_cli.main", *args]


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def run_web(args: argparse.Namespace) -> int:
    """Prepare the data, start API, worker and bridge, wait for Ctrl-C."""
    started = time.perf_counter()
    data_dir: Path = args.data_dir
    if args.reset and data_dir.exists():
        shutil.rmtree(data_dir)
    (data_dir / "logs").mkdir(parents=True, exist_ok=True)
    port = args.port
    if port == 0:
        port = free_port(args.host)
    elif not port_free(args.host, port):
        port = free_port(args.host)
        print(f"port {args.port} is taken: using {port}")
    demo = Demo(data_dir=data_dir, host=args.host, port=port)
    # Ctrl-C even when started from a shell that ignores SIGINT in background jobs; a
    # supervisor's stop (SIGTERM) is the same
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        token, summary, to_seed = prepare_data(demo)
        start_processes(demo, token)
        print_banner(demo, summary, time.perf_counter() - started)
        if to_seed:  # the login page is served meanwhile
            seeding = threading.Thread(target=_seed_or_report, args=(demo,), daemon=True,
                                       name="demo-seed")
            seeding.start()
        return supervise(demo)
    except KeyboardInterrupt:
        print("\nstopping ...")
        return 0
    finally:
        demo.stop()
        if demo.procs:
            print("stopped: " + ", ".join(f"{n} (exit {p.returncode})"
                                          for n, p in demo.procs.items()))


def prepare_data(demo: Demo) -> tuple[str, str, bool]:
    """Migrate and create the demo clinic's accounts and chair (a second or so); (device
    token, summary, whether the patients' histories still have to be seeded)."""
    from backend.services import demo_seed
    from nmes_cli.serve_cmd import migrate

    migrate(demo.database_url)
    engine, factory = _audited_sessions(demo)
    try:
        with factory() as db:
            clinic = demo_seed.find_demo_clinic(db)
            if clinic is not None:
                _, token = demo_seed.renew_device_token(db, clinic=clinic)
                seeded = demo_seed.has_patients(db, clinic=clinic)
                db.commit()
                if seeded:
                    return token, f"the demo clinic of {demo.data_dir} (seeded before)", False
                return token, _being_seeded(), True
            token = demo_seed.seed_accounts(db).device_token
            db.commit()
        return token, _being_seeded(), True
    finally:
        engine.dispose()


def _audited_sessions(demo: Demo) -> tuple[Any, Any]:
    """(engine, session factory) on the demo's database, audited with the same chain key and
    anchor file as the demo's processes."""
    from backend import audit
    from backend.db import make_engine, make_sessionmaker
    from backend.settings import Settings

    engine = make_engine(demo.database_url)
    factory = make_sessionmaker(engine)
    env = demo.env()
    audit.install(factory, Settings(DATABASE_URL=env["DATABASE_URL"], SECRET_KEY=env["SECRET_KEY"],
                                    NMES_DATA_DIR=Path(env["NMES_DATA_DIR"])))
    return engine, factory


def _being_seeded() -> str:
    from backend.services import demo_seed

    codes = [f"{p.code} ({p.sessions} past session{'s' if p.sessions > 1 else ''})"
             if p.sessions else f"{p.code} (new)" for p in demo_seed.DEMO_PATIENTS]
    return (f"{', '.join(codes)}: their past sessions are being simulated by the in-silico "
            "pipeline (nmes.study) and appear in a minute or two")


def seed_histories(demo: Demo) -> None:
    """Simulate and store the demo patients' histories, then queue their next sessions'
    preparation; runs behind the served login page (prints when done)."""
    from backend.services import demo_seed

    t0 = time.perf_counter()
    histories = demo_seed.simulate_histories()
    engine, factory = _audited_sessions(demo)
    try:
        with factory() as db:
            clinic = demo_seed.find_demo_clinic(db)
            assert clinic is not None
            acc = demo_seed.accounts_of(db, clinic=clinic)
            seed = demo_seed.seed_patients(db, accounts_=acc, histories=histories)
            db.commit()
        queue_preparations(demo, factory, seed.closed_session_ids.values())
    finally:
        engine.dispose()
    print(f"{SEEDED_LINE} in {time.perf_counter() - t0:.0f} s: "
          f"{', '.join(seed.patient_ids)}", flush=True)


def _seed_or_report(demo: Demo) -> None:
    try:
        seed_histories(demo)
    except Exception as exc:  # the demo keeps serving; say what went wrong
        print(f"seeding the demo patients failed: {type(exc).__name__}: {exc}",
              file=sys.stderr, flush=True)


def queue_preparations(demo: Demo, factory: Any, session_ids: Any) -> None:
    """What closing a session does in the clinic (:func:`backend.services.flows.session_closed`):
    queue the next session's preparation (train on all past data, tune both references) on the
    demo's broker; the demo's worker runs them."""
    from backend import job_queue
    from backend.services import flows
    from backend.services import sessions as session_service
    from backend.settings import Settings

    env = demo.env()
    job_queue.configure(job_queue.CeleryQueue(Settings(
        DATABASE_URL=env["DATABASE_URL"], NMES_DATA_DIR=Path(env["NMES_DATA_DIR"]),
        SECRET_KEY=env["SECRET_KEY"], REDIS_URL=None, CELERY_BROKER_URL=None)))
    for session_id in session_ids:
        with factory() as db:
            s = session_service.get_session(db, session_id=session_id)
            flows.session_closed(db, session=s)
            db.commit()


def start_processes(demo: Demo, device_token: str) -> None:
    """API, worker, then (once the API is ready) the simulated bridge."""
    from backend.services.demo_seed import BRIDGE_PATIENT
    from workers.embedded import worker_command

    # the demo runs (and stops) the worker itself, so that Ctrl-C stops each in order
    demo.spawn("api", _nmes("serve", "--host", demo.host, "--port", str(demo.port),
                            "--no-migrate", "--no-worker", "--log-level", "warning"))
    demo.spawn("worker", worker_command())
    wait_ready(demo)
    demo.spawn("bridge", _nmes("bridge", "--backend", demo.url, "--simulated",
                               BRIDGE_PATIENT.condition, "--seed", str(BRIDGE_PATIENT.seed),
                               "--journal", str(demo.data_dir / "bridge-journal.sqlite3")),
               extra_env={"NMES_DEVICE_TOKEN": device_token})


def wait_ready(demo: Demo, timeout_s: float = READY_TIMEOUT_S) -> None:
    """Until ``/readyz`` answers 200; RuntimeError with the API's log if it never does."""
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        name = demo.exited()
        if name is not None:
            raise RuntimeError(f"the {name} process ended at start:\n{demo.log_tail(name)}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{demo.url}/readyz", timeout=2.0).status_code == 200:
                return
        time.sleep(0.25)
    raise RuntimeError(f"the API did not become ready in {timeout_s:.0f} s:\n"
                       f"{demo.log_tail('api')}")


def print_banner(demo: Demo, summary: str, elapsed_s: float, out: IO[str] | None = None) -> None:
    """URL, credentials, what is where."""
    from backend.services import demo_seed as ds

    out = out or sys.stdout
    lines = [
        "",
        f"NMES-RISE demo ready at {demo.url}/  ({elapsed_s:.0f} s)",
        f"  clinician : {ds.CLINICIAN_USERNAME} / {ds.CLINICIAN_PASSWORD}",
        f"  admin     : {ds.ADMIN_USERNAME} / {ds.ADMIN_PASSWORD}",
        f"  patients  : {summary}",
        f"  chair     : '{ds.DEVICE_NAME}', a simulated bridge with the virtual knee of "
        f"{ds.BRIDGE_PATIENT.code}",
        f"  data      : {demo.data_dir} (nmes demo --reset starts over); logs in {demo.log_dir}",
        "Ctrl-C stops the API, the worker and the bridge.",
        "",
    ]
    print("\n".join(lines), file=out, flush=True)


def supervise(demo: Demo, poll_s: float = 0.5) -> int:
    """Wait for Ctrl-C; if a subprocess dies, say which and stop the others (exit 1)."""
    while True:
        name = demo.exited()
        if name is not None:
            print(f"the {name} process ended (exit {demo.procs[name].returncode}); "
                  f"its log ends with:\n{demo.log_tail(name)}", file=sys.stderr)
            return 1
        time.sleep(poll_s)


# --- the offline session ---------------------------------------------------------------------

def _controlled(knee: Any, gains: tuple[float, ...], reference: str, condition: str,
                pw0_us: float, pw_upper_us: float, name: str) -> tuple[Any, Any]:
    from nmes.control import RiseController
    from nmes.metrics import run_metrics
    from nmes.protocols import ControlledRun, execute

    controller = RiseController(*gains, pw0_us=pw0_us, pw_upper_us=pw_upper_us)
    rec = execute(ControlledRun(controller, reference, condition), knee, name=name)
    knee.rest(paper.REST_BETWEEN_RUNS_S)
    return rec, run_metrics(reference, rec.t_s, rec.ref_deg, rec.angle_deg)


def _fmt(value: float | None, unit: str) -> str:
    return "NC" if value is None else f"{value:.2f} {unit}"


def run_offline(args: argparse.Namespace) -> int:
    """Simulate the session and write the report."""
    from nmes.plant import VirtualKnee
    from nmes.protocols import IdentificationRun, execute, run_rho_tests, session_pw_upper_us
    from nmes.report import Section, rho_figure, run_figure, table_html, write_html_report

    started = time.perf_counter()
    condition = args.condition
    knee = VirtualKnee.from_preset(condition, args.seed)
    print(f"Virtual {condition} patient, seed {args.seed}")

    rho, rho_runs = run_rho_tests(knee, condition)
    pw_upper_us = session_pw_upper_us(rho.rho_max_us)
    print(f"rho tests: {len(rho_runs)} steps of 4 s -> {rho.advice} "
          f"Upper bound chosen: {pw_upper_us:.0f} us")

    ident = execute(IdentificationRun(rho.rho_min_us, rho.rho_max_us, condition, args.seed),
                    knee, name="identification")
    knee.rest(paper.REST_BETWEEN_RUNS_S)
    print(f"identification run: {ident.duration_s:.0f} s, {len(ident)} samples at "
          f"{ident.ts_s * 1000:.0f} ms")

    rows: list[list[object]] = []
    figures = []
    for reference in ("sine", "step"):
        for label, gains in (("empirical", paper.empirical_gains(1)),
                             ("paper's tuned", paper.PAPER_TUNED_GAINS[condition][reference])):
            rec, m = _controlled(knee, gains, reference, condition, rho.rho_min_us, pw_upper_us,
                                 name=f"{reference}_{label}")
            op = "-" if m.avstd_op_deg is None else "{:.2f} ({:.2f}) deg".format(*m.avstd_op_deg)
            print(f"{reference:4s} {label:14s} gains {gains}: RMSE {_fmt(m.rmse_deg, 'deg')}, "
                  f"TEC {_fmt(m.tec_s, 's')}, AvStd OP {op}")
            rows.append([reference, label, "; ".join(f"{g:g}" for g in gains),
                         _fmt(m.rmse_deg, "deg"), _fmt(m.tec_s, "s"), op])
            figures.append(run_figure(rec, f"{reference}, {label} gains"))

    sections = [
        Section("rho tests", f"<p>{rho.advice} Upper bound chosen: {pw_upper_us:.0f} us.</p>",
                (rho_figure(rho.points, rho.rho_min_us, rho.rho_max_us,
                            theta_min_deg=paper.THETA_MIN_DEG,
                            theta_max_deg=paper.THETA_MAX_DEG[condition]),)),
        Section("identification run", "", (run_figure(ident, "identification excitation",
                                                              show_reference=False),)),
        Section("controlled runs", table_html(
            ["reference", "gains", "alpha1; alpha2; ks; beta", "RMSE", "TEC", "AvStd OP"], rows),
            tuple(figures)),
    ]
    out = write_html_report(Path(args.out), f"Simulated session: virtual {condition} patient "
                                             f"(seed {args.seed})", sections)
    print(f"report: {out.resolve()}  ({time.perf_counter() - started:.1f} s)")
    return 0
