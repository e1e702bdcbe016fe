"""``nmes bench workers``: two worker processes, N patients queued at once.

Seeds N patients, each with one past session (identification run, tuned and empirical runs),
in a fresh database, queues one ``prepare_next_session`` job per patient in a single
transaction, starts two worker processes (solo pool) and waits. Reports the total time from
the queueing to the last job done, the jobs per minute, and checks that every job succeeded
once (one model version and two tuning results per job, none duplicated).

Options: ``--repeats`` is unused (one load run is the measurement); ``--duration-s`` sets the
number of patients (default 20). Stack from the environment: set ``NMES_BENCH_DATABASE_URL``
(a PostgreSQL server URL; a database is created and dropped) and ``CELERY_BROKER_URL`` to
measure PostgreSQL + Redis; otherwise SQLite + the filesystem broker in a temporary folder.
The identification configuration is ``NMES_TRAINING_CONFIG`` (default ``"default"``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

N_WORKERS = 2
DEFAULT_PATIENTS = 20
TIMEOUT_S = 3600.0


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the load and return the figures."""
    n_patients = int(args.duration_s or DEFAULT_PATIENTS)
    with tempfile.TemporaryDirectory(prefix="nmes-bench-workers-") as tmp:
        url, drop = _database(Path(tmp))
        try:
            return _measure(url, Path(tmp), n_patients)
        finally:
            drop()


def _database(tmp: Path) -> tuple[str, Any]:
    base = os.environ.get("NMES_BENCH_DATABASE_URL")
    if not base:
        return f"sqlite:///{tmp / 'bench.sqlite3'}", lambda: None
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    from backend.db import normalise_url

    name = f"nmes_bench_{uuid.uuid4().hex[:8]}"
    admin = create_engine(normalise_url(base), isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    url = make_url(normalise_url(base)).set(database=name).render_as_string(hide_password=False)
    return url, drop


def _measure(url: str, tmp: Path, n_patients: int) -> dict[str, Any]:
    from alembic import command
    from alembic.config import Config
    from sqlalchemy import func, select

    from backend.db import make_engine, make_sessionmaker
    from backend.models import Job, ModelVersion, Patient, TuningRecord
    from backend.services import jobs as job_service
    from backend.services import modeling
    from workers import app as worker_app
    from workers.config import WorkerSettings
    from workers.embedded import start_worker, stop_worker

    root = Path(__file__).resolve().parents[1]
    cfg = Config(str(root / "alembic.ini"))
    cfg.set_main_option("script_location", str(root / "migrations"))
    cfg.set_main_option("sqlalchemy.url", url)
    command.upgrade(cfg, "head")
    env = {"DATABASE_URL": url, "NMES_DATA_DIR": str(tmp / "data"),
           "NMES_QUEUE": f"nmes-bench-{uuid.uuid4().hex[:8]}"}
    os.environ.update(env)
    worker_app.configure(WorkerSettings())
    factory = make_sessionmaker(make_engine(url))
    seed_s = time.perf_counter()
    patient_ids = _seed(factory, n_patients)
    seed_s = time.perf_counter() - seed_s
    procs = []
    try:
        procs = [start_worker(env, hostname=f"bench{i}@%h",
                              log_path=str(tmp / f"worker-{i}.log")) for i in range(N_WORKERS)]
        with factory() as db:
            # the seeding's automatic jobs are cancelled: the load is one job per patient
            for job in db.scalars(select(Job).where(Job.state == "queued")):
                modeling.cancel_job(db, job=job)
            db.commit()
            start = time.perf_counter()
            ids = [job_service.enqueue(db, kind="prepare_next_session",
                                       patient=db.get(Patient, pid),  # type: ignore[arg-type]
                                       requested_by_id=None,
                                       session_id=_last_session(db, pid),
                                       params={"target": "next", "seed": 1}).id
                   for pid in patient_ids]
            db.commit()
        jobs = _wait(factory, ids, start)
        total_s = time.perf_counter() - start
    finally:
        for proc in procs:
            stop_worker(proc)
    with factory() as db:
        models = db.scalar(select(func.count()).select_from(ModelVersion)
                           .where(ModelVersion.job_id.in_(ids)))
        tunings = db.scalar(select(func.count()).select_from(TuningRecord)
                            .where(TuningRecord.job_id.in_(ids)))
    states = [j[0] for j in jobs]
    run_s = sorted(j[1] for j in jobs)
    return {
        "stack": ("postgresql" if url.startswith("postgresql") else "sqlite") + " + "
                 + ("filesystem" if WorkerSettings().embedded_broker else "redis/amqp broker"),
        "workers": N_WORKERS, "patients": n_patients, "seed_s": round(seed_s, 1),
        "total_s": round(total_s, 1), "jobs_per_min": round(60.0 * len(ids) / total_s, 2),
        "median_job_s": round(run_s[len(run_s) // 2], 1),
        "succeeded": states.count("succeeded"), "failed": len(states) - states.count("succeeded"),
        "model_versions": int(models or 0), "tuning_results": int(tunings or 0),
        "duplicates": int(models or 0) - states.count("succeeded"),
        "attempts_max": max(j[2] for j in jobs),
        "config": WorkerSettings().training_config,
    }


def _seed(factory: Any, n_patients: int) -> list[int]:
    from nmes.plant import VirtualKnee
    from tests.integration import seeding

    ids = []
    with factory() as db:
        clinic = seeding.seed_clinic(db, "Bench clinic")
        for i in range(n_patients):
            patient = seeding.new_patient(db, clinic, f"B{i + 1}")
            history = seeding.History(patient_id=patient.id)
            seeding.past_session(db, clinic, patient, VirtualKnee.from_preset("healthy", i),
                                 history)
            ids.append(patient.id)
        db.commit()
    return ids


def _last_session(db: Any, patient_id: int) -> int:
    from sqlalchemy import select

    from backend.models import TherapySession

    sid = db.scalar(select(TherapySession.id).where(TherapySession.patient_id == patient_id)
                    .order_by(TherapySession.number.desc()).limit(1))
    return int(sid)


def _wait(factory: Any, ids: list[int], start: float) -> list[tuple[str, float, int]]:
    from sqlalchemy import select

    from backend.models import Job

    while True:
        with factory() as db:
            rows = db.execute(select(Job.state, Job.started_at, Job.finished_at, Job.attempts)
                              .where(Job.id.in_(ids))).all()
        if all(r.state in ("succeeded", "failed", "cancelled") for r in rows):
            return [(r.state, (r.finished_at - r.started_at).total_seconds()
                     if r.started_at and r.finished_at else 0.0, int(r.attempts)) for r in rows]
        if time.perf_counter() - start > TIMEOUT_S:
            raise RuntimeError(f"jobs not finished after {TIMEOUT_S:g} s")
        time.sleep(0.5)
