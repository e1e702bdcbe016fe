"""The job service: queue the workers' jobs, complete their parameters, derive their identity.

Three job kinds (``Job.kind``):

``train_model``
    train a model on the patient's training data (the identification run and every tuned-gain
    run, never empirical-gain runs) and store it with its lineage.
``tune_gains``
    run the IGA on a stored model for one or both references of a session.
``prepare_next_session``
    both in a row: train, then tune both references, and propose the Bayesian optimiser's
    gains beside the IGA's (``params["bayes"]``: the patient's stored controlled runs and the
    clinic's population, :mod:`backend.services.evidence`; docs/bayes.md). The first-session
    path (``target "current"``) starts when the identification run is stored and tunes for that
    session with the paper's first-session settings; the later-session path (``target
    "next"``) starts when a session is closed and tunes, with the later-session settings, for
    the patient's next session.

A job's parameters are completed when it is queued (the exact run ids, the identification
configuration, one seed, rho_min and the upper bound), so the row says everything the worker
will do, and its identity (``Job.dedup_key``) is derived from them: queueing the same work twice
returns the same job. The task goes to the workers through :mod:`backend.job_queue` after the
commit. The work itself (``workers.steps``) runs the science core's session pipeline
(:mod:`nmes.pipeline`); nothing here trains or tunes, and nothing here imports torch.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from backend import job_queue
from backend.errors import InvalidError
from backend.models import Job, ModelVersion, Patient, Run, RunChunk, TherapySession, utcnow
from backend.services import evidence, modeling, runs
from backend.services import recording_store as store
from backend.settings import Settings
from nmes.identification.config import IdentificationConfig, resolve_config
from nmes.recordings import Recording
from nmes.references import Reference

REFERENCES: tuple[str, ...] = tuple(r.value for r in Reference)
FIRST_SESSION, LATER_SESSION = "first-session", "later-session"
"""The IGA presets of a patient's first and later sessions (``nmes.tuning.PRESETS``)."""
TARGETS = ("current", "next")


def training_run_ids(db: Session, *, patient_id: int) -> list[int]:
    """Ids of the patient's training runs now (SPEC s. 2 and 4): the identification run and
    every tuned-gain run of all past sessions, imported ones included; never empirical ones."""
    return [r.id for r in runs.training_runs(db, patient_id=patient_id)]


@dataclass(frozen=True)
class TrainingRun:
    """One stored training run, loaded: its id, role and samples."""

    run_id: int
    role: str
    recording: Recording


def load_training_runs(db: Session, *, patient_id: int, run_ids: Sequence[int]
                       ) -> list[TrainingRun]:
    """Load the given runs (oldest first), checking they are (still) training data of the
    patient; what a training job trains on.

    Raises
    ------
    InvalidError
        If a run is missing, belongs to another patient or is not training data.
    """
    allowed = {r.id: r for r in runs.training_runs(db, patient_id=patient_id)}
    wanted = sorted(set(int(i) for i in run_ids))
    if not wanted:
        raise InvalidError(f"patient {patient_id} has no training data: store an "
                           "identification run first")
    missing = [i for i in wanted if i not in allowed]
    if missing:
        raise InvalidError(f"runs {missing} are not training data of patient {patient_id} "
                           "(identification or tuned-gain runs with samples)")
    chosen = [allowed[i] for i in wanted]
    cols = store.load_many(db, runs={r.id: list(r.columns or []) for r in chosen})
    return [TrainingRun(r.id, str(r.role), store.to_recording(cols[r.id], name=f"run-{r.id}"))
            for r in chosen]


def enqueue(db: Session, *, kind: str, patient: Patient, requested_by_id: int | None,
            session_id: int | None = None, params: dict[str, Any] | None = None) -> Job:
    """Queue a job for the workers.

    The parameters are completed (run ids, model, settings, seeds) and the job's identity
    derived from them: if the same work is queued, running or done already, that job is
    returned instead of a new one; a failed or cancelled one does not block a new one. The
    task is sent to the broker after ``db`` commits (never if it rolls back); with no broker
    reachable or no worker running, the job stays queued.
    """
    if kind not in modeling.JOB_KINDS:
        raise InvalidError(f"kind must be one of {', '.join(modeling.JOB_KINDS)}, got {kind!r}")
    session = None
    if session_id is not None:
        session = db.get(TherapySession, session_id)
        if session is None or session.patient_id != patient.id:
            raise InvalidError(f"session {session_id} is not a session of patient {patient.code}")
    given = dict(params or {})
    if kind == "train_model":
        full = _training_params(db, patient_id=patient.id, params=given)
    elif session is None:
        raise InvalidError(f"a {kind} job needs session_id")
    elif kind == "tune_gains":
        full = _tuning_params(db, session=session, params=given, target="current")
    else:
        full = _prepare_params(db, session=session, params=given)
    return _insert_job(db, kind=kind, patient_id=patient.id, session_id=session_id,
                       requested_by_id=requested_by_id, params=full)


def enqueue_first_session(db: Session, *, session: TherapySession,
                          requested_by_id: int | None = None) -> Job:
    """Train on the identification run, then tune both references for this session."""
    return enqueue(db, kind="prepare_next_session", patient=session.patient,
                   requested_by_id=requested_by_id, session_id=session.id,
                   params={"target": "current"})


def enqueue_next_session(db: Session, *, session: TherapySession,
                         requested_by_id: int | None = None) -> Job:
    """Retrain on all past data and tune both references for the session after this one."""
    return enqueue(db, kind="prepare_next_session", patient=session.patient,
                   requested_by_id=requested_by_id, session_id=session.id,
                   params={"target": "next"})


def _insert_job(db: Session, *, kind: str, patient_id: int, session_id: int | None,
                requested_by_id: int | None, params: dict[str, Any]) -> Job:
    key = dedup_key(kind, patient_id, session_id, params)
    # a failed or cancelled job gives its identity up, so the same work can be queued again
    db.execute(update(Job).where(Job.dedup_key == key, Job.state.in_(("failed", "cancelled")))
               .values(dedup_key=None))
    task_id = job_queue.new_task_id()
    now = utcnow()
    ins = (pg_insert if db.get_bind().dialect.name == "postgresql" else sqlite_insert)(Job)
    inserted = db.execute(ins.values(
        kind=kind, state="queued", progress={"phase": "queued"}, params=params,
        requested_by_id=requested_by_id, patient_id=patient_id, session_id=session_id,
        celery_task_id=task_id, cancel_requested=False, dedup_key=key, attempts=0,
        created_at=now, updated_at=now).on_conflict_do_nothing(index_elements=["dedup_key"])
        .returning(Job.id)).scalar()
    job = db.scalar(select(Job).where(Job.dedup_key == key)
                    .execution_options(populate_existing=True))
    assert job is not None
    if inserted is not None:  # else the same work was queued before: nothing to send
        job_queue.send_after_commit(db, job_id=job.id, task_id=task_id)
    return job


def dedup_key(kind: str, patient_id: int, session_id: int | None,
              params: dict[str, Any]) -> str:
    """The identity of a job: kind, patient, session, references and a hash of all inputs."""
    refs = ",".join(params.get("references") or []) or "-"
    digest = hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode())
    return f"{kind}:p{patient_id}:s{session_id or '-'}:{refs}:{digest.hexdigest()[:32]}"


def _default_seed(*parts: object) -> int:
    return int(hashlib.sha256(":".join(map(str, parts)).encode()).hexdigest()[:8], 16) % 2**31


def _config_dict(config: str | IdentificationConfig | dict[str, Any] | None) -> dict[str, Any]:
    if config is None:
        return Settings().identification_config()
    if isinstance(config, dict):
        try:
            return IdentificationConfig.from_dict(config).to_dict()
        except (TypeError, ValueError) as exc:
            raise InvalidError(f"config: {exc}") from None
    try:
        return resolve_config(config).to_dict()
    except ValueError as exc:
        raise InvalidError(f"config: {exc}") from None


def _training_params(db: Session, *, patient_id: int, params: dict[str, Any]) -> dict[str, Any]:
    run_ids = params.get("run_ids") or training_run_ids(db, patient_id=patient_id)
    data_ids = sorted(set(int(i) for i in run_ids))
    if not data_ids:
        raise InvalidError(f"patient {patient_id} has no training data yet: store an "
                           "identification run first")
    known = set(training_run_ids(db, patient_id=patient_id))
    if not set(data_ids) <= known:
        raise InvalidError(f"runs {sorted(set(data_ids) - known)} are not training data of "
                           f"patient {patient_id}")
    fingerprint = training_fingerprint(db, run_ids=data_ids)
    seed = params.get("seed")
    return {"run_ids": data_ids, "fingerprint": fingerprint,
            "config": _config_dict(params.get("config")),
            "seed": int(seed) if seed is not None else _default_seed(patient_id, fingerprint)}


def _references(params: dict[str, Any]) -> list[str]:
    refs = params.get("references") or ([params["reference"]] if params.get("reference")
                                        else list(REFERENCES))
    if not isinstance(refs, list) or any(r not in REFERENCES for r in refs):
        raise InvalidError("references must be a list of 'sine' and/or 'step'")
    return [r for r in REFERENCES if r in refs]


def _iga_params(params: dict[str, Any], default_preset: str) -> dict[str, Any]:
    # nmes.tuning loads numba's compiled simulator: only when a tuning job is queued
    from nmes.tuning import PRESETS, IgaSettings

    preset = params.get("preset") or default_preset
    if preset not in PRESETS:
        raise InvalidError(f"preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    iga = params.get("iga")
    if iga:
        try:
            IgaSettings(**iga)
        except (TypeError, ValueError) as exc:
            raise InvalidError(f"iga: {exc}") from None
    return {"preset": preset, "iga": iga or None}


def _rho_of(db: Session, session: TherapySession, latest: bool) -> tuple[float, float] | None:
    """rho_min and the upper bound of the session (or, with ``latest``, of the newest session
    up to it that has them)."""
    if session.rho_min_us is not None and session.pw_upper_us is not None:
        return float(session.rho_min_us), float(session.pw_upper_us)
    if not latest:
        return None
    row = db.execute(select(TherapySession.rho_min_us, TherapySession.pw_upper_us).where(
        TherapySession.patient_id == session.patient_id,
        TherapySession.number <= session.number, TherapySession.rho_min_us.is_not(None),
        TherapySession.pw_upper_us.is_not(None))
        .order_by(TherapySession.number.desc()).limit(1)).first()
    return (float(row.rho_min_us), float(row.pw_upper_us)) if row else None


def _has_identification(db: Session, session_id: int) -> bool:
    return db.scalar(select(Run.id).where(Run.session_id == session_id,
                                          Run.role == "identification").limit(1)) is not None


def _tuning_params(db: Session, *, session: TherapySession, params: dict[str, Any],
                   target: str) -> dict[str, Any]:
    rho = _rho_of(db, session, latest=target == "next")
    if rho is None:
        raise InvalidError(f"session {session.id} has no rho_min/upper bound yet: record the "
                           "rho tests first")
    mv_id = params.get("model_version_id")
    if mv_id is None:
        newest = modeling.list_model_versions(db, patient_id=session.patient_id)
        if not newest:
            raise InvalidError(f"patient {session.patient.code} has no model yet: train one "
                               "first")
        mv_id = newest[0].id
    mv = db.get(ModelVersion, int(mv_id))
    if mv is None or mv.patient_id != session.patient_id:
        raise InvalidError(f"model {mv_id} is not a model of patient {session.patient.code}")
    default = FIRST_SESSION if _has_identification(db, session.id) else LATER_SESSION
    seed = params.get("seed")
    return {"references": _references(params), "model_version_id": mv.id,
            **_iga_params(params, default), "target": target,
            "pw0_us": rho[0], "pw_upper_us": rho[1], "condition": session.patient.condition,
            "seed": int(seed) if seed is not None else _default_seed(session.id, mv.id),
            "bayes": evidence.evidence_params(db, session=session, target=target)}


def _prepare_params(db: Session, *, session: TherapySession,
                    params: dict[str, Any]) -> dict[str, Any]:
    target = params.get("target") or ("next" if session.state == "closed" else "current")
    if target not in TARGETS:
        raise InvalidError(f"target must be one of {', '.join(TARGETS)}, got {target!r}")
    full = _training_params(db, patient_id=session.patient_id, params=params)
    rho = _rho_of(db, session, latest=target == "next")
    refs = _references(params) if rho is not None else []
    full.update({"target": target, "references": refs,
                 **_iga_params(params, FIRST_SESSION if target == "current" else LATER_SESSION),
                 "condition": session.patient.condition,
                 "pw0_us": rho[0] if rho else None, "pw_upper_us": rho[1] if rho else None})
    if refs:
        full["bayes"] = evidence.evidence_params(db, session=session, target=target)
    return full


def training_fingerprint(db: Session, *, run_ids: Sequence[int]) -> str:
    """SHA-256 of the stored content of runs (their chunk digests, in order)."""
    rows = db.execute(select(RunChunk.run_id, RunChunk.seq, RunChunk.digest)
                      .where(RunChunk.run_id.in_(list(run_ids)))
                      .order_by(RunChunk.run_id, RunChunk.seq)).all()
    h = hashlib.sha256()
    for row in rows:
        h.update(f"{row.run_id}:{row.seq}:{row.digest};".encode())
    return h.hexdigest()


