"""Model versions (with lineage), tuning results (ranked candidates, chosen gains) and jobs.

The store side of what the workers compute: :func:`store_model` and :func:`store_tuning` are the
one way a trained model or ranked gains enter the database (the workers' job steps and the demo
seed use them); they take the science core's objects without importing torch.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend import audit
from backend.db import get_or_404
from backend.errors import ConflictError, InvalidError
from backend.models import (
    Job,
    ModelTrainingRun,
    ModelVersion,
    Patient,
    Run,
    TherapySession,
    TuningRecord,
    utcnow,
)
from backend.states import JOB_FINAL, SESSION_STEPS, SessionState
from nmes.control import RiseGains

if TYPE_CHECKING:
    from nmes.bayes.platform import SessionProposal
    from nmes.identification.ensemble import ModelEnsemble
    from nmes.identification.model import TrainedModel
    from nmes.tuning import TuningResult

JOB_KINDS = ("train_model", "tune_gains", "prepare_next_session")
TRAJECTORY_DT_S = 0.05
"""Simulated responses of the candidates are stored at this step (the controller runs at
0.005 s; 1,200 points show a 60 s run faithfully and keep a result under a megabyte)."""
AWAITING_GAINS = SESSION_STEPS[:SESSION_STEPS.index(SessionState.CONTROLLED)]
"""Steps of a session that can still be given prepared gains (before its controlled runs)."""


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
) -> TuningRecord:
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
    tr = TuningRecord(patient_id=session.patient_id, session_id=session.id, reference=reference,
                      candidates=candidates, settings=settings, model_version_id=model_version_id,
                      job_id=job_id)
    db.add(tr)
    db.flush()
    return tr


def get_tuning_result(db: Session, *, tuning_id: int) -> TuningRecord:
    """The tuning result or 404."""
    return get_or_404(db, TuningRecord, tuning_id, "tuning result")


def list_tuning_results(db: Session, *, session_id: int) -> list[TuningRecord]:
    """A session's tuning results."""
    return list(db.scalars(select(TuningRecord).where(TuningRecord.session_id == session_id)
                           .order_by(TuningRecord.id)))


def choose_gains(
    db: Session, *, tuning: TuningRecord, user_id: int, candidate_index: int,
) -> TuningRecord:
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


# --- what the workers compute, stored ------------------------------------------------------

def model_metrics(trained: TrainedModel | ModelEnsemble, data_run_ids: Sequence[int]
                  ) -> dict[str, Any]:
    """What a model version stores as metrics: the report, how and on what it was trained."""
    from nmes.pipeline import HOLDOUT_FRACTION  # the share the pipeline held out

    metrics: dict[str, Any] = trained.report.to_dict() if trained.report is not None else {}
    metrics.update({"config": trained.config.name, "seed": trained.seed,
                    "train_s": trained.train_s, "n_runs": len(data_run_ids),
                    "holdout": f"newest {HOLDOUT_FRACTION:.0%} of the samples (chronological)"})
    return json_safe(metrics)


def store_model(db: Session, *, patient_id: int, trained: TrainedModel | ModelEnsemble,
                run_ids: Sequence[int], job_id: int | None, actor: audit.Actor) -> ModelVersion:
    """Store a trained model (:func:`nmes.pipeline.train_session_model`) with its lineage and
    metrics, audited as ``actor``; a job's second attempt gets the first's."""
    if job_id is not None:
        existing = db.scalar(select(ModelVersion).where(ModelVersion.job_id == job_id))
        if existing is not None:
            return existing
    cfg = trained.config
    mv = create_model_version(
        db, patient_id=patient_id, weights=trained.to_bytes(), run_ids=run_ids,
        metrics=model_metrics(trained, run_ids), ts_s=cfg.ts_s, job_id=job_id,
        architecture=(f"NARX MLP m={cfg.pw_lags} n={cfg.angle_lags}, {cfg.hidden_units} tanh "
                      f"({cfg.name}, {cfg.objective})"))
    audit.record(db, actor=actor, action="create", resource="model_version",
                 resource_id=mv.id, patient_id=patient_id,
                 detail={"job_id": job_id, "run_ids": sorted(set(run_ids))})
    return mv


def tuning_json(result: TuningResult, *, trajectory_dt_s: float = TRAJECTORY_DT_S
                ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(candidates, settings) of a tuning result as the platform stores them.

    Parameters
    ----------
    result : the tuner's ranked candidates (:class:`nmes.tuning.TuningResult`).
    trajectory_dt_s : the step the simulated responses are decimated to.

    Returns
    -------
    Every candidate's gains and costs, with its decimated simulated response where the result
    kept one (a candidate whose response was dropped has no ``response`` key), and the
    settings with the decimated time and reference (and, at the top, the tuner's comparison
    with the patient's best run so far, ``incumbent``, and the science core's
    ``recommendation``); NaN and infinities are None.
    """
    ts_s = float(result.t_s[1] - result.t_s[0])
    step = max(1, round(trajectory_dt_s / ts_s))
    candidates = []
    for c in result.candidates:
        d = c.to_dict()
        if c.angle_deg.size:
            d["response"] = {"angle_deg": _rounded(c.angle_deg[::step]),
                             "pw_us": _rounded(c.pw_us[::step])}
        candidates.append(d)
    settings = {k: v for k, v in result.to_dict().items() if k != "candidates"}
    settings.update({"t_s": _rounded(result.t_s[::step]),
                     "ref_deg": _rounded(result.ref_deg[::step]),
                     "trajectory_dt_s": step * ts_s})
    # what the page says of the patient's best run so far, and which candidate the science
    # core recommends and why (nmes.recommend), at the top where the page reads them
    for key in ("incumbent", "recommendation"):
        if key in result.settings:
            settings[key] = result.settings[key]
    return candidates, json_safe(settings)


PROPOSAL_SOURCE = "bayes"
"""``source`` of the candidate that is the Bayesian optimiser's proposal (after the IGA's)."""


def with_proposal(candidates: list[dict[str, Any]], settings: dict[str, Any],
                  proposal: SessionProposal) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The IGA's (candidates, settings) of :func:`tuning_json` with the optimiser's proposal.

    The proposal is appended as one more candidate (``source`` :data:`PROPOSAL_SOURCE`, its
    simulated response decimated as the IGA's), so the clinician chooses it the same way;
    ``settings["bayes"]`` holds the proposal and the model's best as the GPs judge them,
    ``proposal_index``, ``model_best_index`` (0, the IGA's best) and ``default_index``, the
    candidate the page preselects (docs/bayes.md, "In the platform").
    """
    out = list(candidates)
    bayes: dict[str, Any] = {**proposal.to_dict(), "model_best_index": 0,
                             "proposal_index": None, "default_index": 0}
    if proposal.proposal is not None:
        g = proposal.proposal.gains.as_tuple()
        cand: dict[str, Any] = {
            "gains": dict(zip(("alpha1", "alpha2", "ks", "beta"), g, strict=True)),
            "source": PROPOSAL_SOURCE, "expected_rmse_deg": proposal.proposal.expected_rmse_deg}
        t, angle = proposal.response_t_s, proposal.response_angle_deg
        pw = proposal.response_pw_us
        if t is not None and angle is not None and pw is not None and len(t) > 1:
            step = max(1, round(float(settings.get("trajectory_dt_s") or TRAJECTORY_DT_S)
                                / float(t[1] - t[0])))
            if len(angle[::step]) == len(settings.get("t_s") or []):
                cand["response"] = {"angle_deg": _rounded(angle[::step]),
                                    "pw_us": _rounded(pw[::step])}
        out.append(json_safe(cand))
        bayes["proposal_index"] = len(out) - 1
        if proposal.default_is_proposal:
            bayes["default_index"] = len(out) - 1
    return out, {**settings, "bayes": json_safe(bayes)}


def store_tuning(db: Session, *, patient_id: int, session_id: int | None, target: str,
                 reference: str, candidates: list[dict[str, Any]], settings: dict[str, Any],
                 model_version_id: int, job_id: int | None, actor: audit.Actor
                 ) -> TuningRecord:
    """Store a job's ranked candidates (:func:`tuning_json`); a second attempt gets the first's.

    ``target "current"`` stores them for ``session_id``; ``"next"`` for the patient's next
    session: the open session after ``session_id`` if there is one, else none yet
    (:func:`attach_prepared_tuning` hands them to that session when it reaches tuning).
    """
    if job_id is not None:
        existing = db.scalar(select(TuningRecord).where(TuningRecord.job_id == job_id,
                                                        TuningRecord.reference == reference))
        if existing is not None:
            return existing
    for_session = session_id if target == "current" else _next_open_session(db, patient_id,
                                                                            session_id)
    settings = dict(settings)
    if target == "next":
        settings["prepared_after_session_id"] = session_id
    tr = TuningRecord(patient_id=patient_id, session_id=for_session, reference=reference,
                      candidates=candidates, settings=settings,
                      model_version_id=model_version_id, job_id=job_id)
    db.add(tr)
    db.flush()
    audit.record(db, actor=actor, action="create", resource="tuning_result",
                 resource_id=tr.id, patient_id=patient_id,
                 detail={"job_id": job_id, "reference": reference, "session_id": for_session})
    return tr


def _next_open_session(db: Session, patient_id: int, after_id: int | None) -> int | None:
    after = db.get(TherapySession, after_id) if after_id is not None else None
    stmt = select(TherapySession.id).where(TherapySession.patient_id == patient_id,
                                           TherapySession.state.in_(AWAITING_GAINS))
    if after is not None:
        stmt = stmt.where(TherapySession.number > after.number)
    return db.scalar(stmt.order_by(TherapySession.number.desc()).limit(1))


def attach_prepared_tuning(db: Session, *, session: TherapySession) -> list[TuningRecord]:
    """Give a session the gains prepared for it after the previous session closed.

    Takes the newest unattached tuning result per reference of the patient that was prepared
    after an earlier session of this patient; call it when a later session reaches tuning.
    """
    rows = db.scalars(select(TuningRecord).where(
        TuningRecord.patient_id == session.patient_id, TuningRecord.session_id.is_(None))
        .order_by(TuningRecord.id.desc())).all()
    earlier = set(db.scalars(select(TherapySession.id).where(
        TherapySession.patient_id == session.patient_id,
        TherapySession.number < session.number)))
    attached: dict[str, TuningRecord] = {}
    for tr in rows:
        if tr.reference not in attached and tr.settings.get("prepared_after_session_id") in earlier:
            tr.session_id = session.id
            attached[tr.reference] = tr
    db.flush()
    return list(attached.values())


def tuned_for(tr: TuningRecord) -> tuple[float, float] | None:
    """The (PW0, PW upper bound) in us a tuning result was tuned for, or None if not stored."""
    pw0, upper = tr.settings.get("pw0_us"), tr.settings.get("pw_upper_us")
    return (float(pw0), float(upper)) if pw0 is not None and upper is not None else None


def stale_references(db: Session, *, session: TherapySession) -> list[TuningRecord]:
    """The newest tuning result of each reference of ``session`` that was tuned for another
    PW0 (rho_min) or PW bound than the session's (a later session's gains are prepared after
    the previous session closed, before today's rho tests)."""
    if session.rho_min_us is None or session.pw_upper_us is None:
        return []
    today = (float(session.rho_min_us), float(session.pw_upper_us))
    newest: dict[str, TuningRecord] = {}
    for tr in list_tuning_results(db, session_id=session.id):
        newest[tr.reference] = tr
    return [tr for tr in newest.values() if tuned_for(tr) not in (None, today)]


def _rounded(values: np.ndarray, digits: int = 3) -> list[float | None]:
    return [round(float(v), digits) if math.isfinite(v) else None for v in values.tolist()]


def json_safe(value: Any) -> Any:
    """``value`` with NaN and infinities (not JSON) replaced by None, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value
