"""Production mode on PostgreSQL + Redis: two API processes and two workers, any to any.

The schema comes from an explicit ``nmes migrate``; the API processes run ``nmes serve
--no-migrate`` with ``NMES_ENV=production`` and a real secret. A browser-side subscriber of
the live stream on API process 1 receives every sample that the simulated bridge posts through
API process 2 (the fan-out goes through Redis, not process memory), and training jobs queued
through either process run on either worker.
"""

from __future__ import annotations

import json
import random
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import text

from backend.auth import CSRF_COOKIE, CSRF_HEADER, SESSION_COOKIE
from backend.db import make_engine, make_sessionmaker
from backend.services import accounts, exchange, patients, runs, sessions
from nmes import paper
from tests.support import free_port
from tests.support.processes import Processes, base_env, nmes

pytestmark = [pytest.mark.postgres, pytest.mark.slow]

PASSWORD = "clinician password 1"
SECRET = "a-real-secret-for-the-scaled-test-0123456789"
TRAINING_CONFIG = {"name": "deploy-test", "hidden_units": 8, "max_epochs": 5, "lbfgs_iter": 10}
EMPIRICAL = paper.gains_dict(paper.empirical_gains(1))
JOBS_PER_API = 2


class Browser:
    """A logged-in clinician talking to one API process.

    Production cookies are ``Secure``; this test speaks plain HTTP on loopback, so the cookie
    header is sent by hand (an HTTP client would rightly refuse).
    """

    def __init__(self, url: str, username: str) -> None:
        self.client = httpx.Client(base_url=url, timeout=30)
        r = self.client.post("/api/v1/auth/login",
                             json={"username": username, "password": PASSWORD})
        assert r.status_code == 200, r.text
        self.csrf = str(r.json()["csrf_token"])
        self.headers = {"Cookie": f"{SESSION_COOKIE}={r.cookies[SESSION_COOKIE]}; "
                                  f"{CSRF_COOKIE}={self.csrf}", CSRF_HEADER: self.csrf}

    def get(self, path: str) -> Any:
        r = self.client.get(path, headers=self.headers)
        assert r.status_code == 200, r.text
        return r.json()

    def post(self, path: str, body: dict[str, Any]) -> Any:
        r = self.client.post(path, json=body, headers=self.headers)
        assert r.status_code in (200, 201), r.text
        return r.json()

    def live_events(self, run_id: int, out: list[dict[str, Any]],
                    subscribed: threading.Event) -> None:
        """Read the run's SSE stream until a final status (in a thread)."""
        with self.client.stream("GET", f"/api/v1/runs/{run_id}/live", headers=self.headers,
                                timeout=httpx.Timeout(30, read=60)) as r:
            assert r.status_code == 200
            event = ""
            for line in r.iter_lines():
                if line.startswith("event: "):
                    event = line[7:]
                elif line.startswith("data: "):
                    data = json.loads(line[6:])
                    out.append({"event": event, **data})
                    subscribed.set()  # the first event comes once the subscription stands
                    if event == "status" and data["status"] in runs.TERMINAL:
                        return


def _seed(url: str, recordings_dir: Path) -> dict[str, Any]:
    """Clinic, clinician, device; patient with a past tuned run (training data) and a session
    at the controlled-runs step on the device; one confirmed 3 s controlled run."""
    engine = make_engine(url)
    with make_sessionmaker(engine)() as db:
        # run ids far from the other tiers' (Redis pub/sub channels are not per database)
        first_id = random.randrange(10**6, 10**9)
        db.execute(text(f"ALTER SEQUENCE runs_id_seq RESTART WITH {first_id}"))
        seed = accounts.seed_clinic(db, clinic_name="Scaled clinic", admin_username="admin",
                                    admin_password=PASSWORD, clinician_username="clin",
                                    clinician_password=PASSWORD)
        device, token = accounts.create_device(db, name="chair", clinic_id=seed.clinic.id)
        patient = patients.create_patient(db, clinic_id=seed.clinic.id,
                                          fields={"code": "P1", "condition": "sci"})
        exchange.import_recording(db, patient=patient, name="P1_s1_sine_iga.csv",
                                  csv_text=(recordings_dir / "P1_s1_sine_iga.csv").read_text(),
                                  role="tuned", reference="sine", session_id=None,
                                  created_by_id=seed.clinician.id)
        s = sessions.create_session(db, patient=patient, clinician_id=seed.clinician.id)
        sessions.setup(db, session=s, frequency_hz=25, current_ma=120, electrode="50x90 mm",
                       resting_angle_deg=0.0, device_id=device.id)
        s.state, s.rho_min_us, s.rho_max_us, s.pw_upper_us = "controlled", 120.0, 260.0, 280.0
        run = runs.plan_run(db, session=s, kind="controlled", created_by_id=seed.clinician.id,
                            params={"reference": "sine", "gains_source": "empirical",
                                    "gains": EMPIRICAL, "duration_s": 3.0})
        runs.confirm_run(db, run=run, user_id=seed.clinician.id)
        db.commit()
        ids = {"patient": patient.id, "run": run.id, "token": token}
    engine.dispose()
    return ids


def _stored_samples(url: str, run_id: int) -> np.ndarray:
    from backend.services import recording_store as store

    engine = make_engine(url)
    with make_sessionmaker(engine)() as db:
        run = runs.get_run(db, run_id=run_id)
        cols = store.load_columns(db, run_id=run_id, columns=list(run.columns or []))
    engine.dispose()
    return np.column_stack([cols["t_s"], cols["angle_deg"]])


def _jobs(url: str, ids: list[int]) -> list[Any]:
    from backend.models import Job

    engine = make_engine(url)
    with make_sessionmaker(engine)() as db:
        rows = [(j.id, j.state, j.worker, j.error) for j in
                db.query(Job).filter(Job.id.in_(ids)).order_by(Job.id)]
    engine.dispose()
    return rows


@dataclass
class Scaled:
    """Migrated PostgreSQL with the seed of :func:`_seed`, two API processes, two workers."""

    processes: Processes
    env: dict[str, str]
    database_url: str
    ids: dict[str, Any]
    ports: list[int]

    def browser(self, i: int) -> Browser:
        """The clinician logged in on API process ``i`` (1 or 2)."""
        return Browser(f"http://127.0.0.1:{self.ports[i - 1]}", "clin")


@pytest.fixture
def scaled(processes: Processes, pg_url: str, redis_url: str, recordings_dir: Path,
           tmp_path: Path) -> Scaled:
    """``nmes migrate``, then ``nmes serve --no-migrate`` twice and ``nmes worker`` twice, in
    production mode, all ready."""
    env = base_env(DATABASE_URL=pg_url, REDIS_URL=redis_url, NMES_ENV="production",
                   SECRET_KEY=SECRET, NMES_QUEUE=f"nmes-deploy-{random.randrange(10**9)}",
                   NMES_DATA_DIR=str(tmp_path / "data"), NMES_LOG_FORMAT="json",
                   NMES_TRAINING_CONFIG=json.dumps(TRAINING_CONFIG))
    migrate = processes.start("migrate", nmes("migrate"), env)
    assert migrate.wait(timeout=120) == 0, processes.log("migrate")
    ids = _seed(pg_url, recordings_dir)
    ports = [free_port(), free_port()]
    for i, port in enumerate(ports, 1):
        processes.start(f"api{i}", nmes("serve", "--no-migrate", "--port", str(port)), env)
    for i in (1, 2):
        processes.start(f"worker{i}", nmes("worker", "--pool", "solo",
                                           "--hostname", f"deploy{i}@%h"), env)
    for i, port in enumerate(ports, 1):
        processes.wait_http(f"api{i}", f"http://127.0.0.1:{port}/readyz")
    for i in (1, 2):
        processes.wait_log(f"worker{i}", "ready")
    return Scaled(processes, env, pg_url, ids, ports)


def test_a_subscriber_on_one_api_process_gets_the_samples_posted_through_the_other(
        scaled: Scaled, tmp_path: Path) -> None:
    api1, api2 = scaled.browser(1), scaled.browser(2)
    run_id = scaled.ids["run"]
    events: list[dict[str, Any]] = []
    subscribed = threading.Event()
    reader = threading.Thread(target=api1.live_events, args=(run_id, events, subscribed),
                              daemon=True)
    reader.start()
    assert subscribed.wait(30), "no first event from the live stream"
    scaled.processes.start(
        "bridge", nmes("bridge", "--backend", f"http://127.0.0.1:{scaled.ports[1]}",
                       "--simulated", "sci", "--seed", "3",
                       "--journal", str(tmp_path / "journal.sqlite3"),
                       # this test is about the stream across processes: the link rule is
                       # relaxed for a machine crowded by this tier's other processes (the
                       # timing rules stop only a stalled loop: defaults)
                       "--link-lost-s", "30"),
        {**scaled.env, "NMES_DEVICE_TOKEN": scaled.ids["token"]})
    reader.join(90)
    assert not reader.is_alive(), f"the live stream did not end\n{scaled.processes.logs()}"
    run = api2.get(f"/api/v1/runs/{run_id}")
    assert run["status"] == "completed", (run, scaled.processes.logs())
    chunks = sorted((e for e in events if e["event"] == "chunk"), key=lambda e: e["seq"])
    assert chunks, f"no samples reached API process 1: {events}\n{scaled.processes.logs()}"
    assert [c["seq"] for c in chunks] == list(range(len(chunks)))
    received = np.column_stack([np.concatenate([c["t_s"] for c in chunks]),
                                np.concatenate([c["angle_deg"] for c in chunks])])
    stored = _stored_samples(scaled.database_url, run_id)
    assert stored.shape[0] >= 500  # 3 s at 5 ms
    np.testing.assert_allclose(received, stored, rtol=0, atol=1e-4)  # float32 in the database


def test_jobs_queued_through_either_api_process_run_on_either_worker(scaled: Scaled) -> None:
    browsers = (scaled.browser(1), scaled.browser(2))
    job_ids = [b.post(f"/api/v1/patients/{scaled.ids['patient']}/jobs",
                      {"kind": "train_model", "params": {"seed": 10 * i + k}})["id"]
               for i, b in enumerate(browsers) for k in range(JOBS_PER_API)]
    assert len(set(job_ids)) == 2 * JOBS_PER_API
    started = time.monotonic()
    while True:
        rows = _jobs(scaled.database_url, job_ids)
        states = [state for _, state, _, _ in rows]
        if all(state in ("succeeded", "failed", "cancelled") for state in states):
            break
        waited_s = time.monotonic() - started
        # a worker claims a sent job within seconds; the jobs themselves take longer
        assert waited_s < 60.0 or states.count("queued") < len(states), f"never claimed: {rows}"
        assert waited_s < 240.0, f"jobs not done: {rows}"
        time.sleep(0.5)
    assert all(state == "succeeded" for _, state, _, _ in rows), rows
    worker_pids = {str(scaled.processes.procs[f"worker{i}"].pid) for i in (1, 2)}
    ran_on = {worker.split(":")[1] for _, _, worker, _ in rows}  # host:pid:attempt
    assert ran_on == worker_pids, (rows, worker_pids)
    for b in browsers:  # any API process serves any job's state
        assert {b.get(f"/api/v1/jobs/{j}")["state"] for j in job_ids} == {"succeeded"}
