"""Model versions (with lineage), tuning results (ranked candidates, chosen gains) and jobs."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.db import get_or_404
from backend.errors import ConflictError, InvalidError
from backend.models import (
    Job,
    ModelTrainingRun,
    ModelVersion,
    Patient,
    Run,
    TherapySession,
    TuningResult,
    utcnow,
)
from nmes.control import RiseGains

JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")
JOB_KINDS = ("train_model", "tune_gains", "prepare_next_session")
JOB_FINAL = ("succeeded", "failed", "cancelled")


def create_model_version(
    db: Session, *, patient_id: int, weights: bytes, run_ids: Sequence[int],
    metrics: dict[str, Any], architecture: str = "", ts_s: float | None = None,
    job_id: int | None = None, notes: str = "",
) -> ModelVersion:
    """Store a trained model (opaque weights) with the exact recordings it was trained on."""
    runs = db.scalars(select(Run).where(Run.id.in_(list(run_ids)))).all()
    if len(runs) != len(set(run_ids)) or any(r.patient_id != patient_id for r in runs):
        raise InvalidError("run_ids must be recordings of this patient")
    version = (db.scalar(select(func.max(ModelVersion.version))
                         .where(ModelVersion.patient_id == patient_id)) or 0) + 1
    mv = ModelVersion(patient_id=patient_id, version=version, architecture=architecture,
                      ts_s=ts_s, metrics=metrics, weights=weights,
                      weights_sha256=hashlib.sha256(weights).hexdigest(), job_id=job_id,
                      notes=notes)
    db.add(mv)
    db.flush()
    db.add_all([ModelTrainingRun(model_id=mv.id, run_id=rid) for rid in sorted(set(run_ids))])
    db.flush()
    return mv


def get_model_version(db: Session, *, model_id: int) -> ModelVersion:
    """The model version or 404."""
    return get_or_404(db, ModelVersion, model_id, "model")


def model_lineage(db: Session, *, model_id: int) -> list[int]:
    """Ids of the runs a model was trained on."""
    return list(db.scalars(select(ModelTrainingRun.run_id)
                           .where(ModelTrainingRun.model_id == model_id)
                           .order_by(ModelTrainingRun.run_id)))


def list_model_versions(db: Session, *, patient_id: int) -> list[ModelVersion]:
    """A patient's models, newest first."""
    return list(db.scalars(select(ModelVersion).where(ModelVersion.patient_id == patient_id)
                           .order_by(ModelVersion.version.desc())))


def _check_candidate(c: dict[str, Any], i: int) -> None:
    try:
        RiseGains(float(c["gains"]["alpha1"]), float(c["gains"]["alpha2"]),
                  float(c["gains"]["ks"]), float(c["gains"]["beta"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidError(f"candidates[{i}].gains: {exc}") from None


def create_tuning_result(
    db: Session, *, session: TherapySession, reference: str, candidates: list[dict[str, Any]],
    settings: dict[str, Any], model_version_id: int | None = None, job_id: int | None = None,
) -> TuningResult:
    """Store the IGA's ranked candidates (best first) for one reference of a session."""
    if reference not in ("sine", "step"):
        raise InvalidError("reference must be 'sine' or 'step'")
    if not candidates:
        raise InvalidError("candidates must not be empty")
    for i, c in enumerate(candidates):
        _check_candidate(c, i)
    if model_version_id is not None:
        mv = get_model_version(db, model_id=model_version_id)
        if mv.patient_id != session.patient_id:
            raise InvalidError(f"model {model_version_id} belongs to another patient")
    tr = TuningResult(patient_id=session.patient_id, session_id=session.id, reference=reference,
                      candidates=candidates, settings=settings, model_version_id=model_version_id,
                      job_id=job_id)
    db.add(tr)
    db.flush()
    return tr


def get_tuning_result(db: Session, *, tuning_id: int) -> TuningResult:
    """The tuning result or 404."""
    return get_or_404(db, TuningResult, tuning_id, "tuning result")


def list_tuning_results(db: Session, *, session_id: int) -> list[TuningResult]:
    """A session's tuning results."""
    return list(db.scalars(select(TuningResult).where(TuningResult.session_id == session_id)
                           .order_by(TuningResult.id)))


def choose_gains(
    db: Session, *, tuning: TuningResult, user_id: int, candidate_index: int,
) -> TuningResult:
    """The clinician picks one ranked candidate (allowed while the session is at tuning)."""
    session = db.get(TherapySession, tuning.session_id) if tuning.session_id else None
    if session is not None and session.state not in ("tuning", "controlled"):
        raise ConflictError(f"session {session.id} is at step '{session.state}': gains are chosen "
                            "at the tuning step", state=session.state, next_step=session.state)
    if not 0 <= candidate_index < len(tuning.candidates):
        raise InvalidError(f"candidate_index must be in [0, {len(tuning.candidates) - 1}]")
    tuning.chosen_index = candidate_index
    tuning.chosen_gains = dict(tuning.candidates[candidate_index]["gains"])
    tuning.chosen_by_id, tuning.chosen_at = user_id, utcnow()
    db.flush()
    return tuning


def create_job(
    db: Session, *, kind: str, patient: Patient, requested_by_id: int | None,
    session_id: int | None = None, params: dict[str, Any] | None = None,
) -> Job:
    """Queue a job row (a worker picks it up by id)."""
    if kind not in JOB_KINDS:
        raise InvalidError(f"kind must be one of {', '.join(JOB_KINDS)}, got {kind!r}")
    if session_id is not None:
        s = db.get(TherapySession, session_id)
        if s is None or s.patient_id != patient.id:
            raise InvalidError(f"session {session_id} is not a session of patient {patient.code}")
    job = Job(kind=kind, patient_id=patient.id, session_id=session_id,
              requested_by_id=requested_by_id, params=params or {})
    db.add(job)
    db.flush()
    return job


def get_job(db: Session, *, job_id: int) -> Job:
    """The job or 404."""
    return get_or_404(db, Job, job_id, "job")


def list_jobs(db: Session, *, patient_id: int) -> list[Job]:
    """A patient's jobs, newest first."""
    return list(db.scalars(select(Job).where(Job.patient_id == patient_id)
                           .order_by(Job.id.desc()).limit(100)))


def cancel_job(db: Session, *, job: Job) -> Job:
    """Cancel a queued job at once; ask a running one to stop (the worker polls the flag)."""
    if job.state in JOB_FINAL:
        raise ConflictError(f"job {job.id} is {job.state}: nothing to cancel")
    job.cancel_requested = True
    if job.state == "queued":
        job.state, job.finished_at = "cancelled", utcnow()
    db.flush()
    return job


def update_job(
    db: Session, *, job_id: int, state: str | None = None, progress: dict[str, Any] | None = None,
    result: dict[str, Any] | None = None, error: str | None = None,
    celery_task_id: str | None = None,
) -> Job:
    """Progress and state changes, for the workers."""
    job = get_job(db, job_id=job_id)
    if state is not None:
        if state not in JOB_STATES:
            raise InvalidError(f"state must be one of {', '.join(JOB_STATES)}")
        if job.state in JOB_FINAL:
            raise ConflictError(f"job {job.id} is already {job.state}")
        job.state = state
        if state == "running" and job.started_at is None:
            job.started_at = utcnow()
        if state in JOB_FINAL:
            job.finished_at = utcnow()
    if progress is not None:
        job.progress = progress
    if result is not None:
        job.result = result
    if error is not None:
        job.error = error
    if celery_task_id is not None:
        job.celery_task_id = celery_task_id
    db.flush()
    return job
