"""The job machinery without a worker process: queueing and its identity, claims and leases,
lost leases, the sweep, and the API working with no worker running."""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from backend.errors import InvalidError
from backend.models import Job, ModelVersion, Patient, utcnow
from backend.services import jobs, modeling
from nmes.plant import VirtualKnee
from tests.integration import seeding
from tests.integration.stack import Stack, count, make_stack
from workers import db as worker_db
from workers import steps
from workers.attempt import JobAttempt, JobCancelled, LeaseLost
from workers.config import WorkerSettings, celery_config
from workers.sweeper import sweep


@pytest.fixture(scope="module")
def seeded(tmp_path_factory: pytest.TempPathFactory, worker_id: str) -> tuple[Path, int]:
    """A database at head with a patient with one session (identification, tuned and empirical
    runs) and no jobs, simulated once for the module; (its file, the patient's id)."""
    tmp = tmp_path_factory.mktemp("seeded")
    with contextmanager(make_stack)("embedded", tmp, worker_id) as stack, \
            stack.factory() as db:
        clinic = seeding.seed_clinic(db)
        p = seeding.new_patient(db, clinic, "J1")
        history = seeding.History(patient_id=p.id)
        seeding.past_session(db, clinic, p, VirtualKnee.from_preset("healthy", 2), history,
                             close=False)
        for job in db.scalars(select(Job).where(Job.state == "queued")):
            modeling.cancel_job(db, job=job)
        db.commit()
        return tmp / "nmes.sqlite3", p.id


@pytest.fixture
def embedded(tmp_path: Path, worker_id: str, seeded: tuple[Path, int]) -> Iterator[Stack]:
    """The embedded stack on this test's copy of the module's seeded database."""
    yield from make_stack("embedded", tmp_path, worker_id, template=seeded[0])


@pytest.fixture
def patient(embedded: Stack, seeded: tuple[Path, int]) -> Patient:
    """The seeded patient (detached from its session)."""
    with embedded.factory() as db:
        p = db.get(Patient, seeded[1])
        assert p is not None
        db.expunge(p)
        return p


def _enqueue(db: Session, patient: Patient, **params: object) -> Job:
    job = jobs.enqueue(db, kind="train_model", patient=db.merge(patient),
                              requested_by_id=None, params=dict(params))
    db.commit()
    return job


def _settings(**kw: object) -> WorkerSettings:
    return WorkerSettings(**kw)  # type: ignore[arg-type]


def test_the_same_work_queued_twice_is_one_job(embedded: Stack, patient: Patient) -> None:
    with embedded.factory() as db:
        first = _enqueue(db, patient)
        again = _enqueue(db, patient)
        assert again.id == first.id
        other_seed = _enqueue(db, patient, seed=123)
        assert other_seed.id != first.id
        # a cancelled job does not block the same work queued again
        modeling.cancel_job(db, job=db.get(Job, first.id))  # type: ignore[arg-type]
        db.commit()
        fresh = _enqueue(db, patient)
        assert fresh.id not in (first.id, other_seed.id)
        assert db.get(Job, first.id).dedup_key is None  # type: ignore[union-attr]


def test_queued_parameters_say_everything(embedded: Stack, patient: Patient) -> None:
    with embedded.factory() as db:
        job = _enqueue(db, patient)
        runs = jobs.training_run_ids(db, patient_id=patient.id)
        assert job.params["run_ids"] == runs and len(runs) == 3  # ident + 2 tuned, 1 empirical out
        assert job.params["config"]["name"] == "test-fast"
        assert len(job.params["fingerprint"]) == 64 and isinstance(job.params["seed"], int)
        with pytest.raises(InvalidError, match="not training data"):
            _enqueue(db, patient, run_ids=[runs[0], 10_000])


def test_a_job_without_a_worker_stays_queued_and_its_message_waits(embedded: Stack,
                                                                   patient: Patient) -> None:
    with embedded.factory() as db:
        job = _enqueue(db, patient)
    job = embedded.job(job.id)
    assert job.state == "queued" and job.progress == {"phase": "queued"}
    queue = WorkerSettings().broker_dir / "queue"
    bodies = [json.loads(p.read_text()) for p in queue.iterdir()]
    assert any(b["headers"]["id"] == job.celery_task_id for b in bodies)


def test_a_rolled_back_job_is_never_sent(embedded: Stack, patient: Patient) -> None:
    queue = WorkerSettings().broker_dir / "queue"
    before = set(queue.iterdir()) if queue.exists() else set()
    with embedded.factory() as db:
        jobs.enqueue(db, kind="train_model", patient=db.merge(patient),
                            requested_by_id=None)
        db.rollback()
    assert (set(queue.iterdir()) if queue.exists() else set()) == before
    assert count(embedded.factory, select(Job.id).where(Job.state == "queued")) == 0


def test_one_claim_wins_and_a_live_job_is_not_taken(embedded: Stack, patient: Patient) -> None:
    with embedded.factory() as db:
        job_id = _enqueue(db, patient).id
    f, s = worker_db.session_factory(), _settings()
    a = JobAttempt.claim(f, s, job_id=job_id, task_id="t1")
    assert a is not None and a.attempt == 1
    assert JobAttempt.claim(f, s, job_id=job_id, task_id="t2") is None  # heartbeat is fresh
    # the same message again (redelivered after its worker died) takes over at once
    b = JobAttempt.claim(f, s, job_id=job_id, task_id="t1")
    assert b is not None and b.attempt == 2
    with pytest.raises(LeaseLost):
        a.store(lambda db: None)
    assert a.finish("succeeded", result={}) is False
    assert embedded.job(job_id).worker == b.token


def test_a_stale_job_is_taken_over_and_attempts_are_bounded(embedded: Stack,
                                                            patient: Patient) -> None:
    with embedded.factory() as db:
        job_id = _enqueue(db, patient).id
    f, s = worker_db.session_factory(), _settings(NMES_JOB_MAX_ATTEMPTS=2)

    def age() -> None:
        with f() as db, db.begin():
            db.execute(update(Job).where(Job.id == job_id).values(
                updated_at=utcnow() - dt.timedelta(seconds=s.job_lease_s + 1)))

    assert JobAttempt.claim(f, s, job_id=job_id, task_id="a") is not None
    age()
    assert JobAttempt.claim(f, s, job_id=job_id, task_id="b") is not None
    age()
    assert JobAttempt.claim(f, s, job_id=job_id, task_id="c") is None
    job = embedded.job(job_id)
    assert job.state == "failed" and "gave up after 2 attempts" in (job.error or "")


def test_the_sweep_requeues_a_dead_workers_job_once(embedded: Stack, patient: Patient) -> None:
    with embedded.factory() as db:
        job_id = _enqueue(db, patient).id
    f, s = worker_db.session_factory(), _settings()
    assert JobAttempt.claim(f, s, job_id=job_id, task_id="a") is not None
    sent: list[int] = []
    assert sweep(f, s, sent.append)["requeued"] == []  # still alive
    with f() as db, db.begin():
        db.execute(update(Job).where(Job.id == job_id).values(
            updated_at=utcnow() - dt.timedelta(seconds=s.job_lease_s + 1)))
    out = sweep(f, s, sent.append)
    assert out["requeued"] == [job_id] and sent == [job_id]
    assert sweep(f, s, sent.append)["requeued"] == []  # a second sweeper finds nothing
    job = embedded.job(job_id)
    assert job.state == "queued" and job.worker is None
    assert job.progress["phase"] == "queued again"


def test_a_cancel_before_the_store_stores_nothing(embedded: Stack, patient: Patient) -> None:
    with embedded.factory() as db:
        job_id = _enqueue(db, patient).id
    f, s = worker_db.session_factory(), _settings()
    a = JobAttempt.claim(f, s, job_id=job_id, task_id="a")
    assert a is not None
    with embedded.factory() as db:
        modeling.cancel_job(db, job=modeling.get_job(db, job_id=job_id))
        db.commit()
    stored: list[int] = []
    with pytest.raises(JobCancelled):
        a.store(lambda db: stored.append(1))
    assert stored == []
    a.beat()  # the heartbeat reads the flag too, and the callbacks then stop the work
    with pytest.raises(JobCancelled):
        a.training_progress(0, 1.0)


@pytest.mark.slow  # two trainings (inline); tests/integration/test_workers.py runs them in workers
def test_a_second_attempt_finds_the_first_attempts_model(embedded: Stack,
                                                         patient: Patient) -> None:
    with embedded.factory() as db:
        job = _enqueue(db, patient)
        spec = steps.JobSpec(job.id, job.kind, patient.id, None, dict(job.params))
        first = steps.run_job(steps.InlineRunner(db), spec)
        again = steps.run_job(steps.InlineRunner(db), spec)
        db.commit()
    assert first == again
    assert count(embedded.factory, select(ModelVersion.id)) == 1


def test_settings_pick_the_broker() -> None:
    embedded = _settings(NMES_DATA_DIR="/tmp/nmes-x", CELERY_BROKER_URL=None, REDIS_URL=None)
    assert embedded.broker_url == "filesystem://" and embedded.embedded_broker
    redis = _settings(REDIS_URL="redis://h:6379/1", CELERY_BROKER_URL=None)
    conf = celery_config(redis)
    assert conf["broker_url"] == "redis://h:6379/1" and conf["task_acks_late"]
    assert conf["broker_transport_options"]["visibility_timeout"] > conf["task_time_limit"]
    rabbit = _settings(CELERY_BROKER_URL="amqp://guest:guest@h:5672//",
                       REDIS_URL="redis://h:6379/1")
    assert celery_config(rabbit)["broker_url"].startswith("amqp://")
    with pytest.raises(ValueError, match="NMES_TRAINING_CONFIG"):
        _settings(NMES_TRAINING_CONFIG='{"hidden_units": 0, "name": "x"}'
                  ).identification_config()


def test_the_heartbeat_must_be_able_to_renew_the_lease() -> None:
    defaults = _settings()
    assert defaults.job_lease_s <= 20 and defaults.sweep_interval_s < defaults.job_lease_s
    assert defaults.progress_interval_s * 4 <= defaults.job_lease_s
    with pytest.raises(ValueError, match="NMES_PROGRESS_INTERVAL_S=3 is too long for "
                                         "NMES_JOB_LEASE_S=10"):
        _settings(NMES_PROGRESS_INTERVAL_S=3, NMES_JOB_LEASE_S=10)
