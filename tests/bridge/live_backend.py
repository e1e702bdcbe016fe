"""The real backend in a uvicorn subprocess on a free loopback port, SQLite in a temp folder
(or the empty database ``db_url``, e.g. PostgreSQL).

Set-up goes through the backend's own services (clinic, clinician, device token, a patient
with a session on that device at the controlled-runs step, planned and confirmed runs); the
bridge talks to it over HTTP only. :meth:`LiveBackend.kill` is a SIGKILL (a crash), and
:meth:`LiveBackend.start` brings it back on the same port and database. Its processes (the
backend, and the bridges a test starts with :attr:`LiveBackend.processes`) are supervised by
:class:`tests.support.processes.Processes`.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from alembic import command

from backend.app import create_app
from backend.services import accounts, patients, runs, sessions
from backend.services import recording_store as store
from backend.settings import Settings
from nmes import paper
from tests.support import REPO_ROOT, alembic_config, free_port
from tests.support.processes import Processes

EMPIRICAL_GAINS = paper.gains_dict(paper.empirical_gains(1))


class LiveBackend:
    """A backend process and the handles a test needs (device token, run planning, reads)."""

    def __init__(self, tmp_path: Path, db_url: str | None = None,
                 extra_env: dict[str, str] | None = None) -> None:
        self.tmp_path = tmp_path
        self.extra_env = dict(extra_env or {})
        self.db_url = db_url or f"sqlite:///{tmp_path / 'backend.sqlite3'}"
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.processes = Processes(tmp_path)
        command.upgrade(alembic_config(self.db_url), "head")
        self.app = create_app(Settings(DATABASE_URL=self.db_url, SECRET_KEY="bridge-tests",
                                       NMES_DATA_DIR=str(tmp_path),
                                       REDIS_URL=None, CELERY_BROKER_URL=None))
        self._seed()

    def _seed(self) -> None:
        with self.app.state.sessionmaker() as db:
            seed = accounts.seed_clinic(db, clinic_name="Clinic", admin_username="admin",
                                        admin_password="admin password 1",
                                        clinician_username="clin",
                                        clinician_password="clin password 1")
            device, self.token = accounts.create_device(db, name="chair 1",
                                                        clinic_id=seed.clinic.id)
            patient = patients.create_patient(db, clinic_id=seed.clinic.id,
                                              fields={"code": "H1", "condition": "healthy"})
            s = sessions.create_session(db, patient=patient, clinician_id=seed.clinician.id)
            sessions.setup(db, session=s, frequency_hz=25, current_ma=80, electrode="50x90 mm",
                           resting_angle_deg=0.0, device_id=device.id)
            # jump the wizard to the controlled-runs step with the rho values of the knee
            s.state, s.rho_min_us, s.rho_max_us, s.pw_upper_us = "controlled", 120.0, 240.0, 250.0
            db.commit()
            self.session_id, self.clinician_id = s.id, seed.clinician.id

    def env(self) -> dict[str, str]:
        """Environment of the backend process."""
        return {**os.environ, "DATABASE_URL": self.db_url, "SECRET_KEY": "bridge-tests",
                "NMES_DATA_DIR": str(self.tmp_path), "PYTHONPATH": str(REPO_ROOT),
                **self.extra_env}

    def start(self) -> None:
        """Start uvicorn (process ``backend``, log ``backend.log``) and wait until it answers."""
        self.processes.start(
            "backend",
            [sys.executable, "-m", "uvicorn", "backend.app:create_app", "--factory",
             "--host", "127.0.0.1", "--port", str(self.port), "--log-level", "warning"],
            self.env())
        self.processes.wait_http("backend", self.url + "/healthz", timeout_s=60.0)

    def kill(self) -> None:
        """SIGKILL the backend (a crash)."""
        if self.processes.alive("backend"):
            self.processes.kill("backend")

    def plan_controlled(self, duration_s: float, reference: str = "sine") -> int:
        """Plan and confirm a controlled run with empirical gains; its id."""
        with self.app.state.sessionmaker() as db:
            s = sessions.get_session(db, session_id=self.session_id)
            run = runs.plan_run(db, session=s, kind="controlled", created_by_id=self.clinician_id,
                                params={"reference": reference, "gains_source": "empirical",
                                        "gains": EMPIRICAL_GAINS, "duration_s": duration_s})
            runs.confirm_run(db, run=run, user_id=self.clinician_id)
            db.commit()
            return int(run.id)

    def request_stop(self, run_id: int) -> None:
        """The clinician presses stop in the browser."""
        with self.app.state.sessionmaker() as db:
            runs.request_stop(db, run=runs.get_run(db, run_id=run_id))
            db.commit()

    def run(self, run_id: int) -> dict[str, Any]:
        """The run's row as a dict (status, stop_cause, n_samples, ...)."""
        with self.app.state.sessionmaker() as db:
            r = runs.get_run(db, run_id=run_id)
            return {c.name: getattr(r, c.name) for c in r.__table__.columns}

    def samples_t_s(self, run_id: int) -> np.ndarray:
        """Every stored sample time of the run, in chunk order."""
        with self.app.state.sessionmaker() as db:
            columns = ["t_s", "ref_deg", "angle_deg", "pw_us", "u_us"]  # as the bridge sends
            return store.load_columns(db, run_id=run_id, columns=columns)["t_s"]

    def wait_status(self, run_id: int, statuses: tuple[str, ...], timeout_s: float) -> str:
        """Poll the database until the run reaches one of ``statuses``."""
        deadline = time.monotonic() + timeout_s
        while True:
            status = str(self.run(run_id)["status"])
            if status in statuses or time.monotonic() > deadline:
                return status
            time.sleep(0.1)

    def close(self) -> None:
        """Stop any bridge started with :attr:`processes`, then the backend; release the engine."""
        self.processes.stop_all()
        self.app.state.engine.dispose()
