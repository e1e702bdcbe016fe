"""``nmes bench clinic``: the study's figure measured through the clinic (issue 24, Outcome 7).

A virtual patient the project never saw (``--plant``, ``--condition``, ``--seed``; default the
Hill family's SCI individual 57, which no study cohort holds: subject k of ``nmes study --seed
N`` is individual ``100 N + k``, k = 1..9) is put behind ``nmes bridge --device
bridge.devices.plant:plant_device`` and driven through the whole platform over HTTP in the
order the wizard's scripts call the API, for ``--sessions`` sessions (default 2):

1. setup with the form's defaults (``GET /sessions/{id}`` ``defaults``), the motor point;
2. the automatic rho search (``kind rho_test, mode auto`` with the form's test bound), then
   ``POST /sessions/{id}/rho`` with the suggestion of ``guide.rho_suggestion`` and **without**
   ``pw_upper_us`` (the platform's default bound, ``nmes.protocols.session_pw_upper_us``);
3. the first session's identification run; then every job of the patient to its end (the
   training + tuning the identification queued; in a later session the preparation the close
   queued and the re-tune at today's rho);
4. per reference the newest tuning result's ``recommendation.index`` chosen, tuning complete;
5. per reference three controlled runs: the session's empirical set, the tuned gains, the next
   empirical set (the two sets' order alternates per reference and session), each planned
   when the server's rest (``guide.rest.rest_left_s``; a 409 ``rest_left_s`` is waited out)
   has passed; the clinic's rest is set to ``--rest-s`` by its admin (``PATCH /clinics/{id}``);
6. close; the next session after the bridge is started again on the plant's
   ``next_session(--days)`` (a new day at the chair).

The plant's time follows the wall clock; with ``--rest-s`` shorter than the protocol's rest an
idle gap between runs rests the plant ``protocol rest / --rest-s`` times as long (the device
option ``rest_scale``), so that it recovers as in the study, unless ``--wall-clock-recovery``.

The figure: per session and reference, the tuned RMSE over the mean RMSE of the two empirical
runs; their mean over sessions and references. Beside it, unless ``--study none``, ``nmes
study --quick --sessions N`` on the same plant factory (other individuals: the cohort's), the
same ratio of its sessions. Real time, SQLite, a real worker; everything under a temporary
directory, every process stopped at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from nmes import paper
from nmes.plant_families import PLANT_FAMILIES, build_plant

DEFAULT_PLANT = "hill"
DEFAULT_CONDITION = "sci"
DEFAULT_SEED = 57
"""Not a cohort individual of any ``nmes study --seed N`` (those are 100 N + 1 ... 100 N + 9)."""
DEFAULT_REST_S = 30.0
DEFAULT_DAYS = 2.0
DEFAULT_SESSIONS = 2
DEFAULT_MAX_PW_HOLD_MS = 250.0
"""The bridge's hold limit of the stacks that walk a clinical flow (tests/browser/stack.py's
``FLOW_BRIDGE_ARGS``): a host's freeze on the shared machine must not end the pass; missed
ticks are counted and reported all the same."""
OUTCOME_RATIO = 0.8
OUTCOME_STUDY_MARGIN = 0.1
"""Issue 24, Outcome 7: mean tuned / empirical <= 0.8, and at most 0.1 above the study's."""
REFERENCES = ("sine", "step")
FINISHED = ("completed", "stopped")
JOB_TERMINAL = ("succeeded", "failed", "cancelled")
PASSWORD = "bench-clinic-password-1"
START_TIMEOUT_S = 60.0
RUN_MARGIN_S = 90.0
"""A run may take this much longer than planned (claim, start, upload) before the bench gives up."""
POLL_S = 0.5
STOP_TIMEOUT_S = {"bridge": 15.0, "worker": 20.0, "server": 10.0}
STOP_SIGNAL = {"bridge": signal.SIGINT, "worker": signal.SIGTERM, "server": signal.SIGTERM}
BROKER_ENV = ("REDIS_URL", "CELERY_BROKER_URL", "CELERY_RESULT_BACKEND", "DATABASE_URL",
              "NMES_DATA_DIR", "SECRET_KEY", "NMES_ENV")

OPTIONS: list[tuple[str, dict[str, Any]]] = [
    ("--plant", {"default": DEFAULT_PLANT, "metavar": "MODULE:FACTORY",
                 "help": f"the virtual patient's family: {', '.join(PLANT_FAMILIES)} or "
                         f"MODULE:FACTORY (FACTORY(condition, seed)); default {DEFAULT_PLANT}"}),
    ("--condition", {"choices": ["healthy", "sci"], "default": DEFAULT_CONDITION,
                     "help": f"the patient's condition (default {DEFAULT_CONDITION})"}),
    ("--seed", {"type": int, "default": DEFAULT_SEED,
                "help": f"the individual (default {DEFAULT_SEED}: in no study cohort)"}),
    ("--sessions", {"type": int, "default": DEFAULT_SESSIONS,
                    "help": f"sessions of the patient (default {DEFAULT_SESSIONS})"}),
    ("--days", {"type": float, "default": DEFAULT_DAYS,
                "help": f"days between sessions: the plant's next_session(days) "
                        f"(default {DEFAULT_DAYS:g})"}),
    ("--rest-s", {"type": float, "default": DEFAULT_REST_S,
                  "help": "the clinic's rest between runs, set by its admin (default "
                          f"{DEFAULT_REST_S:g} s; the protocol's is "
                          f"{paper.REST_BETWEEN_RUNS_S:g} s, about 1 h a pass)"}),
    ("--wall-clock-recovery", {"action": "store_true",
                               "help": "the plant rests only the wall clock's time between "
                                       "runs (default: as long as the protocol's rest)"}),
    ("--rho", {"choices": ["auto", "steps"], "default": "auto",
               "help": "auto: the automatic rho search (the bridge rests 60 s between its "
                       "steps); steps: single 4 s tests at the PWs the same search asks for, "
                       "back to back (a harness check, not the figure)"}),
    ("--run-s", {"type": float, "default": None,
                 "help": "controlled run length (default the protocol's; shorter: a harness "
                         "check, not the figure)"}),
    ("--identification-s", {"type": float, "default": None,
                            "help": "identification run length (default the protocol's)"}),
    ("--max-pw-hold-ms", {"type": float, "default": DEFAULT_MAX_PW_HOLD_MS,
                          "help": "the bridge's --max-pw-hold-ms (default "
                                  f"{DEFAULT_MAX_PW_HOLD_MS:g}, the flow tests' value)"}),
    ("--study", {"choices": ["both", "individual", "quick", "none"], "default": "both",
                 "help": "the study's figure beside, after the pass: individual: the study's "
                         "pipeline (nmes.study.simulate_subject) on this very individual; "
                         "quick: nmes study --quick --sessions N on the same plant factory "
                         "(the cohort's individuals); default both"}),
    ("--study-seed", {"type": int, "default": 0, "help": "nmes study --seed (default 0)"}),
    ("--timeout-s", {"type": float, "default": 900.0,
                     "help": "the longest wait for one job or the tuning results (default 900)"}),
    ("--keep-dir", {"action": "store_true",
                    "help": "keep the temporary directory (database, logs) and print it"}),
]
"""The target's own options (``nmes_cli.bench_cmd.TARGET_OPTIONS['clinic']``)."""


class BenchError(RuntimeError):
    """The pass could not go on: what failed, with the processes' logs."""


# --- the figure (pure) -------------------------------------------------------------------------

def empirical_pair(session_number: int) -> tuple[int, int]:
    """The paper's empirical sets a session's controlled runs compare with: its own
    (:func:`nmes.paper.empirical_gains`'s rule) and the next one (numbers 1-5)."""
    n = len(paper.EMPIRICAL_GAINS)
    own = (session_number - 1) % n + 1
    return own, own % n + 1


def controlled_plan(session_number: int) -> list[tuple[str, str, int | None]]:
    """The controlled runs of a session: per reference (reference, "empirical", set number),
    (reference, "tuned", None), (reference, "empirical", the other set); the tuned run always
    between the two, the empirical sets' order alternating per reference and session."""
    own, nxt = empirical_pair(session_number)
    plan: list[tuple[str, str, int | None]] = []
    for i, ref in enumerate(REFERENCES):
        first, last = (own, nxt) if (session_number + i) % 2 == 1 else (nxt, own)
        plan += [(ref, "empirical", first), (ref, "tuned", None), (ref, "empirical", last)]
    return plan


def _mean(values: Sequence[float]) -> float | None:
    return float(sum(values) / len(values)) if values else None


def reference_ratio(tuned_rmse_deg: float | None,
                    empirical_rmse_deg: Sequence[float | None]) -> dict[str, Any]:
    """One session's reference: tuned RMSE / mean RMSE of its empirical runs.

    NC runs (RMSE None) are left out of the mean and counted; the ratio is None when the tuned
    run is NC or every empirical run is.
    """
    emp = [float(v) for v in empirical_rmse_deg if v is not None]
    emp_mean = _mean(emp)
    ratio = (float(tuned_rmse_deg) / emp_mean
             if tuned_rmse_deg is not None and emp_mean else None)
    return {"tuned_rmse_deg": tuned_rmse_deg, "empirical_rmse_deg": list(empirical_rmse_deg),
            "mean_empirical_rmse_deg": emp_mean, "ratio": ratio,
            "tuned_nc": int(tuned_rmse_deg is None),
            "empirical_nc": sum(v is None for v in empirical_rmse_deg)}


def aggregate(sessions: Sequence[dict[str, dict[str, Any]]]) -> dict[str, Any]:
    """The figure over sessions: ``sessions[k][reference]`` is :func:`reference_ratio`'s.

    Returns the mean ratio over every session and reference that has one
    (``mean_ratio``), per reference over the sessions, and the study's way (per reference the
    mean tuned RMSE over the mean empirical RMSE of all runs, ``pooled``), with NC counts.
    """
    ratios = [s[ref]["ratio"] for s in sessions for ref in REFERENCES
              if ref in s and s[ref]["ratio"] is not None]
    out: dict[str, Any] = {"mean_ratio": _mean(ratios), "ratios": len(ratios),
                           "by_reference": {}, "pooled": {}}
    for ref in REFERENCES:
        rows = [s[ref] for s in sessions if ref in s]
        r = [row["ratio"] for row in rows if row["ratio"] is not None]
        tuned = [row["tuned_rmse_deg"] for row in rows if row["tuned_rmse_deg"] is not None]
        emp = [v for row in rows for v in row["empirical_rmse_deg"] if v is not None]
        t_mean, e_mean = _mean(tuned), _mean(emp)
        out["by_reference"][ref] = {"mean_ratio": _mean(r), "sessions": len(rows)}
        out["pooled"][ref] = {
            "mean_tuned_rmse_deg": t_mean, "mean_empirical_rmse_deg": e_mean,
            "ratio": t_mean / e_mean if t_mean is not None and e_mean else None,
            "tuned_nc": sum(row["tuned_nc"] for row in rows),
            "empirical_nc": sum(row["empirical_nc"] for row in rows)}
    out["tuned_nc"] = sum(v["tuned_nc"] for v in out["pooled"].values())
    out["empirical_nc"] = sum(v["empirical_nc"] for v in out["pooled"].values())
    return out


def study_figure(doc: dict[str, Any], condition: str | None = None) -> dict[str, Any]:
    """The same figure from an ``nmes study`` ``study.json``: per session and reference the
    tuned RMSE over the session's (one) empirical RMSE (``condition``: only its subjects)."""
    sessions = []
    for s in doc.get("sessions", []):
        if condition is not None and s.get("condition") != condition:
            continue
        sessions.append({ref: reference_ratio(
            (s["runs"].get(ref, {}).get("tuned") or {}).get("rmse_deg"),
            [(s["runs"].get(ref, {}).get("empirical") or {}).get("rmse_deg")])
            for ref in REFERENCES if s["runs"].get(ref)})
    out = aggregate(sessions)
    out["sessions"] = len(sessions)
    return out


def plant_rest_scale(rest_s: float, wall_clock: bool) -> float:
    """How much longer than the wall clock the plant rests between runs: the protocol's rest
    over the clinic's (at least 1), or 1 with ``wall_clock``."""
    if wall_clock or rest_s >= paper.REST_BETWEEN_RUNS_S:
        return 1.0
    return paper.REST_BETWEEN_RUNS_S / max(rest_s, 1.0)


def check_options(args: argparse.Namespace) -> None:
    """Refuse options that cannot make a pass (ValueError naming the option)."""
    if args.sessions < 1:
        raise ValueError(f"--sessions must be >= 1, got {args.sessions}")
    if not (math.isfinite(args.days) and args.days > 0):
        raise ValueError(f"--days must be > 0, got {args.days:g}")
    if not (math.isfinite(args.rest_s) and 0 <= args.rest_s <= 3600):
        raise ValueError(f"--rest-s must be in [0, 3600] s, got {args.rest_s:g}")
    for name in ("run_s", "identification_s"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be > 0 s, got {value:g}")
    if not (math.isfinite(args.timeout_s) and args.timeout_s > 0):
        raise ValueError(f"--timeout-s must be > 0 s, got {args.timeout_s:g}")
    build_plant(args.plant, args.condition, args.seed)  # a clear ValueError before any process


# --- the stack ---------------------------------------------------------------------------------

def _die_with_parent() -> None:
    """In the child: SIGTERM when the bench dies, even by SIGKILL (Linux only)."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def _nmes(*args: str) -> list[str]:
    return [sys.executable, "-m", "nmes_cli.main", *args]


@dataclass
class ClinicStack:
    """API server (uvicorn), ``nmes worker`` and ``nmes bridge`` on an SQLite database in
    ``tmp``; their logs in ``tmp/logs``."""

    tmp: Path
    port: int
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    pids: list[int] = field(default_factory=list)
    """Every process started (a test checks that none is left)."""
    ids: dict[str, int] = field(default_factory=dict)
    device_token: str = ""
    secret: str = field(default_factory=lambda: secrets.token_urlsafe(32))

    @property
    def url(self) -> str:
        """Base URL of the API."""
        return f"http://127.0.0.1:{self.port}"

    @property
    def db_url(self) -> str:
        """The SQLite database."""
        return f"sqlite:///{(self.tmp / 'nmes.sqlite3').as_posix()}"

    def env(self) -> dict[str, str]:
        """The embedded broker and the database under ``tmp``; nothing of the developer's."""
        env = {k: v for k, v in os.environ.items() if k not in BROKER_ENV}
        env.update(DATABASE_URL=self.db_url, NMES_DATA_DIR=str(self.tmp / "data"),
                   SECRET_KEY=self.secret, NMES_ENV="development", PYTHONUNBUFFERED="1")
        return env

    def seed(self) -> None:
        """Schema at head; one clinic, its admin and clinician, one device."""
        from sqlalchemy.orm import sessionmaker

        from backend.db import make_engine
        from backend.services import accounts
        from nmes_cli.serve_cmd import migrate

        migrate(self.db_url)
        engine = make_engine(self.db_url)
        with sessionmaker(engine)() as db:
            clinic = accounts.create_clinic(db, name="Bench clinic")
            accounts.create_user(db, username="admin", password=PASSWORD, role="admin",
                                 clinic_id=clinic.id, full_name="Bench Admin")
            accounts.create_user(db, username="clinician", password=PASSWORD, role="clinician",
                                 clinic_id=clinic.id, full_name="Bench Clinician")
            device, token = accounts.create_device(db, name="Bench chair", clinic_id=clinic.id)
            db.commit()
            self.ids.update(clinic=clinic.id, device=device.id)
            self.device_token = token
        engine.dispose()

    def spawn(self, name: str, argv: list[str]) -> None:
        """Start ``argv`` in its own session, output to ``logs/<name>.log`` (appended)."""
        (self.tmp / "logs").mkdir(parents=True, exist_ok=True)
        with open(self.tmp / "logs" / f"{name}.log", "ab") as log:
            self.procs[name] = subprocess.Popen(
                argv, cwd=self.tmp, env=self.env(), stdin=subprocess.DEVNULL, stdout=log,
                stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_die_with_parent)
        self.pids.append(self.procs[name].pid)

    def log(self, name: str, n_chars: int = 2500) -> str:
        """The end of a process's log."""
        path = self.tmp / "logs" / f"{name}.log"
        return path.read_text(errors="replace")[-n_chars:] if path.exists() else ""

    def logs(self) -> str:
        """The end of every log (for an error message)."""
        return "\n".join(f"--- {name}.log\n{self.log(name)}" for name in self.procs)

    def check_alive(self) -> None:
        """BenchError if a process ended."""
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise BenchError(f"the {name} process ended (exit {proc.returncode})\n"
                                 f"{self.logs()}")

    def start_server(self) -> None:
        """uvicorn; until ``/healthz`` answers."""
        import httpx

        self.spawn("server", [sys.executable, "-m", "uvicorn", "backend.app:create_app",
                              "--factory", "--host", "127.0.0.1", "--port", str(self.port),
                              "--log-level", "warning"])
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            self.check_alive()
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.url}/healthz", timeout=2.0).status_code == 200:
                    return
            time.sleep(0.25)
        raise BenchError(f"the API did not answer /healthz in {START_TIMEOUT_S:g} s\n"
                         f"{self.logs()}")

    def start_worker(self) -> None:
        """``nmes worker`` on the embedded broker."""
        self.spawn("worker", _nmes("worker"))

    def start_bridge(self, device_options: dict[str, str], max_pw_hold_ms: float) -> None:
        """``nmes bridge`` on the plant device (a bridge running already is stopped first)."""
        self.stop_one("bridge")
        opts = [a for k, v in device_options.items() for a in ("--device-option", f"{k}={v}")]
        self.spawn("bridge", _nmes("bridge", "--backend", self.url, "--token",
                                   self.device_token, "--device",
                                   "bridge.devices.plant:plant_device", *opts, "--journal",
                                   str(self.tmp / "bridge-journal.sqlite3"),
                                   "--max-pw-hold-ms", f"{max_pw_hold_ms:g}"))

    def stop_one(self, name: str) -> None:
        """Its stop signal (the bridge SIGINT: it ends a run safely and drains its uploads),
        SIGKILL after a timeout."""
        proc = self.procs.pop(name, None)
        if proc is None or proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, STOP_SIGNAL[name])
        try:
            proc.wait(timeout=STOP_TIMEOUT_S[name])
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)

    def stop(self) -> None:
        """Bridge, worker, server, in that order."""
        for name in ("bridge", "worker", "server"):
            self.stop_one(name)


# --- the wizard's calls ------------------------------------------------------------------------

class Api:
    """A logged-in client (session cookie + CSRF header) that raises :class:`BenchError`."""

    def __init__(self, stack: ClinicStack, username: str) -> None:
        import httpx

        self.stack = stack
        self.client = httpx.Client(base_url=stack.url, timeout=30)
        r = self.client.post("/api/v1/auth/login",
                             json={"username": username, "password": PASSWORD})
        if r.status_code != 200:
            raise BenchError(f"login of {username}: {r.status_code} {r.text}")
        self.client.headers["X-CSRF-Token"] = r.json()["csrf_token"]

    def request(self, method: str, url: str, body: dict[str, Any] | None = None) -> Any:
        """One call; the response (any status)."""
        import httpx

        try:
            return self.client.request(method, url, json=body)
        except httpx.HTTPError as exc:
            self.stack.check_alive()
            raise BenchError(f"{method} {url}: {type(exc).__name__}: {exc}") from exc

    def call(self, method: str, url: str, body: dict[str, Any] | None = None,
             status: int = 200) -> Any:
        """One call that must answer ``status``; its JSON."""
        r = self.request(method, url, body)
        if r.status_code != status:
            raise BenchError(f"{method} {url}: {r.status_code} {r.text[:1000]}")
        return r.json()

    def close(self) -> None:
        """Close the connection pool."""
        self.client.close()


def wait_until(stack: ClinicStack, what: str, timeout_s: float,
               poll: Callable[[], Any]) -> Any:
    """Poll until ``poll()`` is truthy; BenchError with the logs on timeout or a dead process."""
    deadline = time.monotonic() + timeout_s
    while True:
        out = poll()
        if out:
            return out
        stack.check_alive()
        if time.monotonic() > deadline:
            raise BenchError(f"timed out after {timeout_s:g} s waiting for {what}\n"
                             f"{stack.logs()}")
        time.sleep(POLL_S)


@dataclass
class Pass:
    """One pass: the stack, the clinician's client and what was seen."""

    stack: ClinicStack
    api: Api
    args: argparse.Namespace
    rest_409: int = 0
    rest_waited_s: float = 0.0
    log: Callable[[str], None] = print

    def run(self, sid: int, plan: dict[str, Any], rested: bool) -> dict[str, Any]:
        """Plan (after the server's rest when ``rested``), confirm, wait until finished."""
        if rested:
            left = float(self.api.call("GET", f"/api/v1/sessions/{sid}")["guide"]["rest"]
                         ["rest_left_s"])
            if left > 0:
                self.rest_waited_s += left
                time.sleep(left)
        for _attempt in range(10):
            r = self.api.request("POST", f"/api/v1/sessions/{sid}/runs", plan)
            if r.status_code == 409 and "rest_left_s" in r.json():
                self.rest_409 += 1  # the server's clock and ours: wait what it says is left
                wait = float(r.json()["rest_left_s"]) + 0.2
                self.rest_waited_s += wait
                time.sleep(wait)
                continue
            if r.status_code != 201:
                raise BenchError(f"plan {plan}: {r.status_code} {r.text[:1000]}")
            break
        else:
            raise BenchError(f"plan {plan}: the server kept answering 409 rest")
        planned = r.json()
        self.api.call("POST", f"/api/v1/runs/{planned['id']}/confirm")
        timeout = float(planned["duration_s"]) + RUN_MARGIN_S

        def finished() -> dict[str, Any] | None:
            run = self.api.call("GET", f"/api/v1/runs/{planned['id']}")
            if run["status"] == "cancelled":
                raise BenchError(f"run {planned['id']} ({plan}) was cancelled\n"
                                 f"{self.stack.logs()}")
            return run if run["status"] in FINISHED else None

        done: dict[str, Any] = wait_until(self.stack, f"run {planned['id']} ({plan})",
                                          timeout, finished)
        if done["metrics"] is None and done["kind"] == "controlled":
            done["metrics"] = self.api.call("GET", f"/api/v1/runs/{done['id']}/metrics")[
                "metrics"]
        return done

    def wait_jobs(self, pid: int) -> list[dict[str, Any]]:
        """Until every job of the patient has ended; BenchError if one failed."""
        def ended() -> list[dict[str, Any]] | None:
            jobs: list[dict[str, Any]] = self.api.call("GET", f"/api/v1/patients/{pid}/jobs")
            return jobs if all(j["state"] in JOB_TERMINAL for j in jobs) else None

        jobs: list[dict[str, Any]] = wait_until(self.stack, f"the jobs of patient {pid}",
                                                self.args.timeout_s, ended)
        failed = [j for j in jobs if j["state"] != "succeeded"]
        if failed:
            raise BenchError("jobs did not succeed: " + "; ".join(
                f"{j['id']} {j['kind']} {j['state']}: {j['error']}" for j in failed)
                + f"\n{self.stack.logs()}")
        return jobs


def _timing(run: dict[str, Any]) -> dict[str, Any]:
    t = run.get("timing") or {}
    return {"missed_deadlines": int(t.get("missed_deadlines") or 0),
            "ticks": run["n_samples"], "flagged": run.get("timing_flag") is not None}


def rho_tests(p: Pass, sid: int, test_upper_us: float) -> list[dict[str, Any]]:
    """The rho page's tests: the automatic search (one run), or with ``--rho steps`` single
    steps at the PWs :class:`nmes.protocols.RhoSearch` asks for."""
    if p.args.rho == "auto":
        return [p.run(sid, {"kind": "rho_test", "mode": "auto", "pw_upper_us": test_upper_us},
                      rested=False)]
    from nmes.protocols import RhoSearch

    search = RhoSearch(condition=p.args.condition)
    runs = []
    while (pw := search.next_pw_us()) is not None:
        r = p.run(sid, {"kind": "rho_test", "mode": "single", "pw_us": pw,
                        "pw_upper_us": test_upper_us}, rested=False)
        steps = (r.get("rho_result") or {}).get("steps") or []
        if not steps:
            raise BenchError(f"rho step at {pw:g} us: no result ({r['status']}, "
                             f"{r['stop_cause']})")
        search.record(pw, steps[0]["angle_deg"])
        runs.append(r)
    return runs


def run_session(p: Pass, pid: int, number: int) -> dict[str, Any]:
    """One session of the wizard; what it measured."""
    api, args, stack = p.api, p.args, p.stack
    started = time.monotonic()
    sid = api.call("POST", f"/api/v1/patients/{pid}/sessions", {}, 201)["id"]
    base = f"/api/v1/sessions/{sid}"
    detail = api.call("GET", base)
    d = detail["defaults"]
    setup = {"frequency_hz": d["frequency_hz"], "current_ma": d["current_ma"],
             "electrode": d["electrode"], "resting_angle_deg": d["resting_angle_deg"],
             "device_id": d["device_id"] or stack.ids["device"]}
    api.call("POST", f"{base}/setup", setup)
    motor = d.get("previous_motor_point") or {"description": "vastus medialis, 3 cm above "
                                                             "the patella"}
    api.call("POST", f"{base}/motor-point", {"description": motor["description"]})
    p.log(f"session {number} ({sid}): setup {setup['current_ma']:g} mA "
          f"{setup['frequency_hz']:g} Hz; rho tests ({args.rho})")

    # the rho page's test form: the automatic search under the stimulator's limit
    from nmes.control import STIMULATOR_PW_LIMIT_US

    rho_runs = rho_tests(p, sid, STIMULATOR_PW_LIMIT_US)
    suggestion = api.call("GET", base)["guide"]["rho_suggestion"]
    if suggestion.get("rho_min_us") is None or suggestion.get("rho_max_us") is None:
        raise BenchError(f"no rho suggestion after the search: {suggestion}; "
                         f"rho results {[r.get('rho_result') for r in rho_runs]}")
    rho = {"rho_min_us": round(float(suggestion["rho_min_us"])),
           "rho_max_us": round(float(suggestion["rho_max_us"]))}
    out = api.call("POST", f"{base}/rho", rho)  # no pw_upper_us: the platform's default bound
    state = out["session"]["state"]
    pw_upper = out["session"]["pw_upper_us"]
    p.log(f"  rho {rho['rho_min_us']}-{rho['rho_max_us']} us, bound {pw_upper:g} us "
          f"(suggested {suggestion.get('pw_upper_us')}); state {state}")

    ident = None
    if state == "identification":
        plan: dict[str, Any] = {"kind": "identification"}
        if args.identification_s is not None:
            plan["duration_s"] = args.identification_s
        ident = p.run(sid, plan, rested=True)
        p.log(f"  identification run {ident['id']} {ident['status']} "
              f"({ident['n_samples']} samples)")
        api.call("POST", f"{base}/identification/complete")
    t_jobs = time.monotonic()
    jobs = p.wait_jobs(pid)
    tuning_wait_s = time.monotonic() - t_jobs

    def newest() -> dict[str, dict[str, Any]] | None:
        latest: dict[str, dict[str, Any]] = {}
        for tr in api.call("GET", f"{base}/tuning-results"):
            if tr["reference"] not in latest or tr["id"] > latest[tr["reference"]]["id"]:
                latest[tr["reference"]] = tr
        return latest if set(REFERENCES) <= set(latest) else None

    tunings: dict[str, dict[str, Any]] = wait_until(stack, f"tuning results of session {sid}",
                                                    args.timeout_s, newest)
    picked = {}
    for ref, tr in tunings.items():
        rec = tr["recommendation"] or {}
        index = int(rec.get("index", 0))
        api.call("POST", f"/api/v1/tuning-results/{tr['id']}/choose",
                 {"candidate_index": index})
        picked[ref] = {"tuning_result_id": tr["id"], "index": index, "kind": rec.get("kind"),
                       "reason": rec.get("reason"), "empirical_set": rec.get("empirical_set"),
                       "tuned_for": rec.get("tuned_for"), "stale": rec.get("stale"),
                       "gains": tr["candidates"][index]["gains"]}
        p.log(f"  {ref}: candidate {index} ({rec.get('kind')}) of tuning {tr['id']}, tuned for "
              f"{rec.get('tuned_for')}")
    api.call("POST", f"{base}/tuning/complete", {})

    runs: list[dict[str, Any]] = []
    for ref, source, set_number in controlled_plan(number):
        plan = {"kind": "controlled", "reference": ref, "gains_source": source}
        if source == "empirical":
            assert set_number is not None
            plan["gains"] = paper.gains_dict(paper.empirical_gains(set_number))
        if args.run_s is not None:
            plan["duration_s"] = args.run_s
        r = p.run(sid, plan, rested=True)
        m = r["metrics"] or {}
        runs.append({"id": r["id"], "reference": ref, "gains_source": source,
                     "empirical_set": set_number, "status": r["status"],
                     "stop_cause": r["stop_cause"], "rmse_deg": m.get("rmse_deg"),
                     "tec_s": m.get("tec_s"), "pw0_us": r["pw0_us"],
                     "pw_upper_us": r["pw_upper_us"],
                     "gains": {k: r[k] for k in ("alpha1", "alpha2", "ks", "beta")},
                     **_timing(r)})
        p.log(f"  {ref} {source}{'' if set_number is None else f' set {set_number}'}: "
              f"run {r['id']} {r['status']}, RMSE {_fmt(m.get('rmse_deg'))}"
              + ("" if m.get("rmse_deg") is None else " deg"))
    api.call("POST", f"{base}/close", {})
    # what the controlled page does on close: the next session's preparation, if not queued
    jobs_now = api.call("GET", f"/api/v1/patients/{pid}/jobs")
    if not any(j["kind"] == "prepare_next_session" and j["session_id"] == sid
               for j in jobs_now):
        api.call("POST", f"/api/v1/patients/{pid}/jobs",
                 {"kind": "prepare_next_session", "session_id": sid,
                  "params": {"target": "next"}}, 201)

    by_ref = {}
    for ref in REFERENCES:
        tuned = [r for r in runs if r["reference"] == ref and r["gains_source"] == "tuned"]
        emp = [r for r in runs if r["reference"] == ref and r["gains_source"] == "empirical"]
        by_ref[ref] = reference_ratio(tuned[0]["rmse_deg"], [r["rmse_deg"] for r in emp])
    all_runs = rho_runs + ([ident] if ident else [])
    stimulating = [_timing(r) | {"id": r["id"], "kind": r["kind"], "status": r["status"]}
                   for r in all_runs] + [
        {k: r[k] for k in ("id", "status", "missed_deadlines", "ticks", "flagged")}
        | {"kind": "controlled"} for r in runs]
    return {"number": number, "session_id": sid, "setup": setup, "rho": rho,
            "pw_upper_us": pw_upper, "suggested_pw_upper_us": suggestion.get("pw_upper_us"),
            "identification": None if ident is None else {
                "id": ident["id"], "status": ident["status"], "n_samples": ident["n_samples"]},
            "jobs": [{"id": j["id"], "kind": j["kind"], "state": j["state"],
                      "session_id": j["session_id"]} for j in jobs],
            "tuning_wait_s": round(tuning_wait_s, 1), "picked": picked, "runs": runs,
            "by_reference": by_ref, "timing": stimulating,
            "elapsed_s": round(time.monotonic() - started, 1)}


def run_study(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    """``nmes study --quick --sessions N`` on the same plant factory; its figure."""
    out = tmp / "study"
    family = ["--plant-family", args.plant] if args.plant in PLANT_FAMILIES else \
        ["--plant", args.plant]
    argv = ["study", "--quick", "--sessions", str(args.sessions), "--seed",
            str(args.study_seed), "--no-compare", "--ranking-sets", "0", *family,
            "--out", str(out)]
    started = time.monotonic()
    proc = subprocess.run(_nmes(*argv), cwd=tmp, capture_output=True, text=True,
                          timeout=max(args.timeout_s, 1800.0), check=False)
    if proc.returncode != 0:
        raise BenchError(f"nmes {' '.join(argv)} failed ({proc.returncode}):\n"
                         f"{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    doc = json.loads((out / "study.json").read_text())
    subjects = [{"name": s["name"], "condition": s["condition"], "seed": s["seed"]}
                for s in doc["meta"]["subjects"]]
    return {"command": "nmes " + " ".join(a for a in argv if not a.startswith(str(tmp)))
            .replace(" --out", ""),
            "subjects": subjects, "elapsed_s": round(time.monotonic() - started, 1),
            "all": study_figure(doc), "same_condition": study_figure(doc, args.condition)}


def study_individual(args: argparse.Namespace) -> dict[str, Any]:
    """The study's pipeline on the pass's own individual: ``nmes.study.simulate_subject`` of
    ``--sessions`` sessions of ``--plant`` (condition, seed), as ``nmes study`` runs each subject
    (its protocol's rests, its days between sessions), without the current-only comparison and
    the ranking check (neither changes the runs); the same figure."""
    from nmes.study import SessionOptions, session_summary
    from nmes.study.cohort import SubjectSpec, days_between_sessions
    from nmes.study.session import simulate_subject

    started = time.monotonic()
    spec = SubjectSpec(f"U{args.seed}", args.condition, args.sessions, args.seed)
    outcomes = simulate_subject(spec, options=SessionOptions(compare_current_only=False,
                                                             ranking_sets=0),
                                plant=args.plant)
    doc = {"sessions": [session_summary(o) for o in outcomes]}
    fig = study_figure(doc)
    fig["by_session"] = [{ref: {g: (s["runs"][ref].get(g) or {}).get("rmse_deg")
                                for g in ("empirical", "tuned")}
                          for ref in REFERENCES if ref in s["runs"]}
                         | {"pw_upper_us": s["pw_upper_us"], "rho_min_us": s["rho_min_us"],
                            "rho_max_us": s["rho_max_us"]} for s in doc["sessions"]]
    return {"what": f"nmes.study.simulate_subject({spec.name}: {args.plant} {args.condition} "
                    f"individual {args.seed}, {args.sessions} sessions)",
            "days_between_sessions": days_between_sessions(args.seed, args.sessions),
            "elapsed_s": round(time.monotonic() - started, 1), "figure": fig}


def _fmt(value: Any, digits: int = 2) -> str:
    return "NC" if value is None else f"{float(value):.{digits}f}"


def table(result: dict[str, Any]) -> str:
    """The readable table of a pass."""
    lines = [f"nmes bench clinic: {result['patient']}",
             f"  rest between runs {result['rest_s']:g} s (server's, clinic setting); the plant "
             f"rests x{result['plant_rest_scale']:g} the wall clock between runs "
             f"({result['plant_rest_note']})",
             f"  days between sessions {result['days']:g} ({result['days_note']})",
             "", "session  reference  tuned RMSE  empirical RMSE (sets)      tuned / empirical"]
    for s in result["sessions"]:
        for ref in REFERENCES:
            row = s["by_reference"][ref]
            sets = [r["empirical_set"] for r in s["runs"]
                    if r["reference"] == ref and r["gains_source"] == "empirical"]
            emp = ", ".join(f"{_fmt(v)} (E{k})" for v, k in zip(row["empirical_rmse_deg"],
                                                                  sets, strict=True))
            lines.append(f"{s['number']:>7}  {ref:9}  {_fmt(row['tuned_rmse_deg']):>10}  "
                         f"{emp:26} {_fmt(row['ratio']):>6}")
        lines.append(f"         rho {s['rho']['rho_min_us']}-{s['rho']['rho_max_us']} us, bound "
                     f"{s['pw_upper_us']:g} us; picked "
                     + ", ".join(f"{ref} #{v['index']} ({v['kind']}"
                                 + ("" if not v.get("empirical_set") else
                                    f": the paper's set E{v['empirical_set']}") + ")"
                                 for ref, v in s["picked"].items())
                     + f"; {s['elapsed_s']:.0f} s")
    f = result["figure"]
    as_empirical = sum(bool(v.get("empirical_set")) for s in result["sessions"]
                       for v in s["picked"].values())
    lines += ["", f"mean tuned / empirical over {f['ratios']} session-references: "
              f"{_fmt(f['mean_ratio'])}  (sine {_fmt(f['by_reference']['sine']['mean_ratio'])},"
              f" step {_fmt(f['by_reference']['step']['mean_ratio'])}; the study's pooled way: "
              f"sine {_fmt(f['pooled']['sine']['ratio'])}, "
              f"step {_fmt(f['pooled']['step']['ratio'])})",
              f"NC runs: tuned {f['tuned_nc']}, empirical {f['empirical_nc']}; recommended "
              f"gains that are one of the paper's empirical sets: {as_empirical}",
              f"missed ticks: {result['timing']['missed_deadlines']} of "
              f"{result['timing']['ticks']} in {result['timing']['runs']} runs; "
              f"{result['timing']['flagged']} runs flagged (> 0.1 %), worst "
              f"{100 * result['timing']['worst_fraction']:.2f} %",
              f"server's rest: {result['rest_409']} plans refused 409, "
              f"{result['rest_waited_s']:.0f} s waited"]
    ind = (result.get("study") or {}).get("individual")
    if ind:
        f_ind = ind["figure"]
        lines += [f"study's pipeline on the same individual: {ind['what']}, days "
                  f"{ind['days_between_sessions']} ({ind['elapsed_s']:.0f} s): mean tuned / "
                  f"empirical {_fmt(f_ind['mean_ratio'])} over {f_ind['ratios']} (sine "
                  f"{_fmt(f_ind['by_reference']['sine']['mean_ratio'])}, step "
                  f"{_fmt(f_ind['by_reference']['step']['mean_ratio'])}; one empirical set "
                  "per session)"]
    st = (result.get("study") or {}).get("quick")
    if st:
        lines += [f"study beside: {st['command']} ({st['elapsed_s']:.0f} s; individuals "
                  + ", ".join(f"{s['name']} {s['condition']} {s['seed']}"
                              for s in st["subjects"])
                  + f", not {result['seed']})",
                  f"  all subjects: mean tuned / empirical {_fmt(st['all']['mean_ratio'])} over "
                  f"{st['all']['ratios']}; {result['condition']} only: "
                  f"{_fmt(st['same_condition']['mean_ratio'])} over "
                  f"{st['same_condition']['ratios']}"]
    if result.get("minus_study") is not None:
        lines.append(f"clinic - study ({result['minus_study_what']}): "
                     f"{result['minus_study']:+.2f}")
    goal = f["mean_ratio"] is not None and f["mean_ratio"] <= OUTCOME_RATIO
    lines.append(f"issue 24's goal: mean tuned / empirical <= {OUTCOME_RATIO:g}: "
                 f"{'met' if goal else 'not met'}"
                 + ("" if result.get("minus_study") is None else
                    f"; no worse than the study's by more than {OUTCOME_STUDY_MARGIN:g}: "
                    + ("met" if result["minus_study"] <= OUTCOME_STUDY_MARGIN else "not met")))
    lines.append(f"total {result['elapsed_s']:.0f} s")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """``nmes bench clinic``: one pass of ``--sessions`` sessions; the figure (the readable
    table is :func:`table`'s). A bad option or a pass that cannot go on exits with the reason
    (SystemExit), after every process is stopped."""
    try:
        check_options(args)
    except ValueError as exc:
        raise SystemExit(f"nmes bench clinic: {exc}") from None
    # SIGTERM (and SIGINT, which a shell's background job ignores) end the pass through its
    # finally: every process stopped, the temporary directory removed
    old = {sig: signal.signal(sig, _raise_interrupt) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        return _run(args)
    except BenchError as exc:
        raise SystemExit(f"nmes bench clinic: {exc}") from None
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _run(args: argparse.Namespace) -> dict[str, Any]:
    from nmes_cli.demo_cmd import free_port

    started = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="nmes-bench-clinic-"))
    scale = plant_rest_scale(args.rest_s, args.wall_clock_recovery)
    log = (lambda msg: print(msg, file=sys.stderr, flush=True)) if args.json else \
        (lambda msg: print(msg, flush=True))
    stack = ClinicStack(tmp, free_port())
    sessions: list[dict[str, Any]] = []
    p: Pass | None = None
    try:
        log(f"the clinic pass in {tmp}")
        stack.seed()
        stack.start_server()
        stack.start_worker()
        admin = Api(stack, "admin")
        admin.call("PATCH", f"/api/v1/clinics/{stack.ids['clinic']}",
                   {"rest_between_runs_s": args.rest_s})
        admin.close()
        p = Pass(stack, Api(stack, "clinician"), args, log=log)
        patient = p.api.call("POST", "/api/v1/patients",
                             {"code": f"BENCH-{args.seed}", "condition": args.condition}, 201)
        for k in range(args.sessions):
            # a new day at the chair: the individual built again, k days of next_session
            stack.start_bridge({"plant": args.plant, "condition": args.condition,
                                "seed": str(args.seed), "days": f"{args.days:g}",
                                "later_sessions": str(k), "rest_scale": f"{scale:g}"},
                               args.max_pw_hold_ms)
            sessions.append(run_session(p, patient["id"], k + 1))
        p.wait_jobs(patient["id"])  # the last close's preparation: no job left running
    finally:
        if p is not None:
            p.api.close()
        stack.stop()
        if not args.keep_dir and sys.exc_info()[0] is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    pass_s = time.monotonic() - started
    study: dict[str, Any] = {}
    for name, compute in (("individual", lambda: study_individual(args)),
                          ("quick", lambda: run_study(args, tmp))):
        if args.study not in ("both", name):
            continue
        log(f"the study beside: {name}")
        try:  # the pass's figure is kept whatever happens to the one beside
            study[name] = compute()
        except Exception as exc:
            study[f"{name}_error"] = f"{type(exc).__name__}: {exc}"
            log(f"the study beside ({name}) failed: {study[f'{name}_error']}")
    if args.keep_dir:
        log(f"kept {tmp}")
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    assert p is not None
    timing = [t for s in sessions for t in s["timing"]]
    figure = aggregate([s["by_reference"] for s in sessions])
    result: dict[str, Any] = {
        "patient": f"plant {args.plant}, {args.condition} individual {args.seed} (in no "
                   "nmes study cohort)" if args.seed % 100 not in range(1, 10) else
                   f"plant {args.plant}, {args.condition} individual {args.seed}",
        "plant": args.plant, "condition": args.condition, "seed": args.seed,
        "command": "nmes bench clinic " + " ".join(_given(args)),
        "rest_s": args.rest_s, "protocol_rest_s": paper.REST_BETWEEN_RUNS_S,
        "plant_rest_scale": scale,
        "plant_rest_note": "the wall clock's rest" if scale == 1 else
        f"an idle gap of the clinic's {args.rest_s:g} s rests the plant "
        f"{args.rest_s * scale:g} s, as the protocol's rest would",
        "days": args.days,
        "days_note": "the bridge is started again each session on the individual built "
                     "afresh and moved on by next_session(days) once per earlier session",
        "max_pw_hold_ms": args.max_pw_hold_ms,
        "run_s": args.run_s, "identification_s": args.identification_s,
        "sessions": sessions, "figure": figure,
        "timing": {"runs": len(timing),
                   "missed_deadlines": sum(t["missed_deadlines"] for t in timing),
                   "ticks": sum(t["ticks"] for t in timing),
                   "flagged": sum(t["flagged"] for t in timing),
                   "worst_fraction": max((t["missed_deadlines"] / t["ticks"] for t in timing
                                          if t["ticks"]), default=0.0)},
        "rest_409": p.rest_409, "rest_waited_s": round(p.rest_waited_s, 1),
        "pass_s": round(pass_s, 1), "study": study or None,
        "tmp_dir": str(tmp), "kept": bool(args.keep_dir), "pids": stack.pids,
        "elapsed_s": round(time.monotonic() - started, 1)}
    beside = [("the same individual in the study's pipeline",
               study["individual"]["figure"]["mean_ratio"])] if "individual" in study else []
    if "quick" in study:
        beside.append((f"nmes study --quick, its {args.condition} subjects",
                       study["quick"]["same_condition"]["mean_ratio"]))
    for what, value in beside:
        if figure["mean_ratio"] is not None and value is not None:
            result["minus_study"] = figure["mean_ratio"] - value
            result["minus_study_what"] = what
            break
    return result


def _given(args: argparse.Namespace) -> list[str]:
    """The options of the pass as a command line (every one, defaults included)."""
    out = []
    for flag, options in OPTIONS:
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if options.get("action") == "store_true":
            if value:
                out.append(flag)
        elif value is not None:
            out += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    return out
