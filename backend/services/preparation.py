"""Preparing a patient's sessions: train the NARX model from what is stored, tune the RISE gains,
and queue those jobs for the workers (SPEC sections 2, 4 and 5).

Three job kinds (``Job.kind``):

``train_model``
    train a model on the patient's training data (the identification run and every tuned-gain
    run, never empirical-gain runs) and store it with its lineage.
``tune_gains``
    run the IGA on a stored model for one or both references of a session.
``prepare_next_session``
    both in a row: train, then tune both references. The first-session path (``target
    "current"``) starts when the identification run is stored and tunes for that session with
    the paper's first-session settings; the later-session path (``target "next"``) starts when a
    session is closed and tunes, with the later-session settings, for the patient's next
    session.

A job's parameters are completed when it is queued (the exact run ids, the identification
configuration, seeds, rho_min and the upper bound), so the row says everything the worker will
do, and its identity (``Job.dedup_key``) is derived from them: queueing the same work twice
returns the same job. The work itself is :func:`run_job`, written against :class:`JobRunner`
so that the Celery worker (leases, progress, cancellation, one transaction per step) and a
plain caller (:class:`InlineRunner`: the caller's session and transaction) share it. Every
step looks for what an earlier attempt of the same job stored before doing it again, and the
database refuses a second model version per job and a second tuning result per (job,
reference), so a retried or duplicated task stores each result once.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

import numpy as np
from sqlalchemy import select, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from backend import audit
from backend.db import get_or_404
from backend.errors import InvalidError
from backend.models import (
    Job,
    ModelVersion,
    Patient,
    Run,
    RunChunk,
    TherapySession,
    TuningResult,
    utcnow,
)
from backend.services import modeling
from backend.services import recording_store as store
from nmes.recordings import Recording

if TYPE_CHECKING:  # torch is imported by the functions that train, not by the API
    from nmes.identification import IdentificationConfig, TrainedModel
    from nmes.tuning import TuningResult as IgaResult

T = TypeVar("T")
ProgressFn = Callable[[int, float], None]

REFERENCES = ("sine", "step")
FIRST_SESSION, LATER_SESSION = "first-session", "later-session"
TARGETS = ("current", "next")
HOLDOUT_FRACTION = 0.15
"""The newest share of the training samples the identification report is computed on."""
TRAJECTORY_DT_S = 0.05
"""Simulated responses of the candidates are stored at this step (the controller runs at
0.005 s; 1,200 points show a 60 s run faithfully and keep a result under a megabyte)."""
OPEN_SESSION_STATES = ("setup", "motor_point", "rho_tests", "identification", "tuning")
WORKER_ACTOR = "worker"


# --- how a job is run ------------------------------------------------------------------------

@dataclass(frozen=True)
class JobSpec:
    """What a job asks for: a snapshot of its row (``id`` None for a direct call)."""

    id: int | None
    kind: str
    patient_id: int
    session_id: int | None
    params: dict[str, Any]


class JobRunner(Protocol):
    """The environment a job runs in: transactions, progress, and who is acting."""

    actor_name: str

    def read(self, fn: Callable[[Session], T]) -> T:
        """Run ``fn`` in a short read transaction."""

    def store(self, fn: Callable[[Session], T]) -> T:
        """Run ``fn`` in a write transaction that commits only while the job is still ours
        and not cancelled."""

    def phase(self, phase: str, **info: Any) -> None:
        """A new stage starts (replaces the stage-specific progress)."""

    def training_progress(self, epoch: int, loss: float) -> None:
        """One training epoch finished; raises to stop the job."""

    def tuning_progress(self, reference: str) -> ProgressFn:
        """The IGA progress callback of ``reference``; it raises to stop the job."""


class InlineRunner:
    """Run a job in the caller's session and transaction, without progress (scripts, tests)."""

    actor_name = "inline"

    def __init__(self, db: Session) -> None:
        self.db = db

    def read(self, fn: Callable[[Session], T]) -> T:
        return fn(self.db)

    def store(self, fn: Callable[[Session], T]) -> T:
        return fn(self.db)

    def phase(self, phase: str, **info: Any) -> None:
        return None

    def training_progress(self, epoch: int, loss: float) -> None:
        return None

    def tuning_progress(self, reference: str) -> ProgressFn:
        return lambda generation, best_cost: None


def run_job(runner: JobRunner, spec: JobSpec) -> dict[str, Any]:
    """Do the work of a job and return its result (ids of what it stored).

    Raises
    ------
    InvalidError
        On a kind this module does not run or parameters that no longer hold (e.g. a training
        run that was deleted).
    """
    if spec.kind == "train_model":
        mv_id = _train_step(runner, spec)
        return {"model_version_id": mv_id}
    if spec.kind == "tune_gains":
        mv_id = int(spec.params["model_version_id"])
        ids = {ref: _tune_step(runner, spec, ref, mv_id) for ref in spec.params["references"]}
        return {"model_version_id": mv_id, "tuning_result_ids": ids}
    if spec.kind == "prepare_next_session":
        mv_id = _train_step(runner, spec)
        ids = {ref: _tune_step(runner, spec, ref, mv_id) for ref in spec.params["references"]}
        return {"model_version_id": mv_id, "tuning_result_ids": ids,
                "target": spec.params["target"]}
    raise InvalidError(f"job kind {spec.kind!r} is not run by the workers")


def _train_step(runner: JobRunner, spec: JobSpec) -> int:
    from nmes.identification import IdentificationConfig

    p = spec.params
    done = runner.read(lambda db: _model_of_job(db, spec.id))
    if done is not None:
        return done
    data = runner.read(lambda db: load_training_data(db, patient_id=spec.patient_id,
                                                     run_ids=p["run_ids"]))
    config = IdentificationConfig.from_dict(p["config"])
    runner.phase("training", epochs=_expected_epochs(config), n_runs=len(data.run_ids))
    trained = fit_model(data, config=config, seed=int(p["seed"]),
                        progress=runner.training_progress)
    runner.phase("storing model")
    mv = runner.store(lambda db: store_model(db, patient_id=spec.patient_id, trained=trained,
                                             run_ids=data.run_ids, job_id=spec.id,
                                             actor_name=runner.actor_name))
    return mv.id


def _tune_step(runner: JobRunner, spec: JobSpec, reference: str, model_version_id: int) -> int:
    p = spec.params
    done = runner.read(lambda db: _tuning_of_job(db, spec.id, reference))
    if done is not None:
        return done
    weights = runner.read(lambda db: _model_weights(db, model_version_id, spec.patient_id))
    settings = _iga_settings(p)
    runner.phase("tuning", reference=reference, generations=_expected_generations(settings))
    outcome = tune_model(weights, reference=reference, condition=p["condition"],
                         pw0_us=float(p["pw0_us"]), pw_upper_us=float(p["pw_upper_us"]),
                         preset=settings, seed=int(p["seed"]),
                         progress=runner.tuning_progress(reference))
    outcome.settings.update({"preset": p["preset"], "model_version_id": model_version_id,
                             "target": p["target"], "pw0_us": p["pw0_us"],
                             "pw_upper_us": p["pw_upper_us"]})
    runner.phase("storing candidates", reference=reference)
    tr = runner.store(lambda db: store_tuning(
        db, patient_id=spec.patient_id, session_id=spec.session_id, target=p["target"],
        reference=reference, outcome=outcome, model_version_id=model_version_id,
        job_id=spec.id, actor_name=runner.actor_name))
    return tr.id


def _model_of_job(db: Session, job_id: int | None) -> int | None:
    if job_id is None:
        return None
    return db.scalar(select(ModelVersion.id).where(ModelVersion.job_id == job_id))


def _tuning_of_job(db: Session, job_id: int | None, reference: str) -> int | None:
    if job_id is None:
        return None
    return db.scalar(select(TuningResult.id).where(TuningResult.job_id == job_id,
                                                   TuningResult.reference == reference))


def _model_weights(db: Session, model_version_id: int, patient_id: int) -> bytes:
    mv = db.get(ModelVersion, model_version_id)
    if mv is None or mv.patient_id != patient_id:
        raise InvalidError(f"model {model_version_id} is not a model of patient {patient_id}")
    return bytes(mv.weights)


def _expected_epochs(config: IdentificationConfig) -> int:
    if config.objective == "free_run":
        from nmes.identification.training import WARM_START_EPOCHS

        return WARM_START_EPOCHS + config.max_epochs
    return config.max_epochs


def _iga_settings(params: dict[str, Any]) -> Any:
    from nmes.tuning import IgaSettings, preset_settings

    if params.get("iga"):
        return IgaSettings(**params["iga"])
    return preset_settings(params["preset"])


def _expected_generations(settings: Any) -> int:
    return int(settings.restarts * (settings.generations + settings.cga_generations))


# --- training ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainingData:
    """The recordings a model is trained on, oldest first, with their run ids and roles."""

    run_ids: list[int]
    roles: list[str]
    recordings: list[Recording]


def training_run_ids(db: Session, *, patient_id: int) -> list[int]:
    """Ids of the patient's training runs now (SPEC s. 2 and 4): the identification run and
    every tuned-gain run of all past sessions, imported ones included; never empirical ones."""
    return [r.id for r in _training_runs(db, patient_id)]


def _training_runs(db: Session, patient_id: int) -> list[Run]:
    # imported here: runs and sessions import this module for their hooks
    from backend.services.runs import training_runs

    return training_runs(db, patient_id=patient_id)


def load_training_data(db: Session, *, patient_id: int, run_ids: Sequence[int]) -> TrainingData:
    """Load the given runs, checking they are (still) training data of the patient.

    Raises
    ------
    InvalidError
        If a run is missing, belongs to another patient or is not training data.
    """
    allowed = {r.id: r for r in _training_runs(db, patient_id)}
    wanted = sorted(set(int(i) for i in run_ids))
    if not wanted:
        raise InvalidError(f"patient {patient_id} has no training data: store an "
                           "identification run first")
    missing = [i for i in wanted if i not in allowed]
    if missing:
        raise InvalidError(f"runs {missing} are not training data of patient {patient_id} "
                           "(identification or tuned-gain runs with samples)")
    runs = [allowed[i] for i in wanted]
    cols = store.load_many(db, runs={r.id: list(r.columns or []) for r in runs})
    recordings = [store.to_recording(cols[r.id], name=f"run-{r.id}") for r in runs]
    return TrainingData(run_ids=wanted, roles=[str(r.role) for r in runs],
                        recordings=recordings)


def training_fingerprint(db: Session, *, run_ids: Sequence[int]) -> str:
    """SHA-256 of the stored content of runs (their chunk digests, in order)."""
    rows = db.execute(select(RunChunk.run_id, RunChunk.seq, RunChunk.digest)
                      .where(RunChunk.run_id.in_(list(run_ids)))
                      .order_by(RunChunk.run_id, RunChunk.seq)).all()
    h = hashlib.sha256()
    for row in rows:
        h.update(f"{row.run_id}:{row.seq}:{row.digest};".encode())
    return h.hexdigest()


def _at_model_ts(rec: Recording, ts_s: float) -> Recording:
    """A recording resampled to the model's Ts, so a time split counts model samples."""
    from nmes.identification.dataset import resample

    s = resample(rec, ts_s)
    t = float(rec.t_s[0]) + ts_s * np.arange(len(s), dtype=np.float64)
    return Recording(t_s=t, ref_deg=np.interp(t, rec.t_s, rec.ref_deg), angle_deg=s.angle_deg,
                     pw_us=s.pw_us, name=rec.name)


def fit_model(data: TrainingData, *, config: IdentificationConfig, seed: int,
              progress: ProgressFn | None = None) -> TrainedModel:
    """Train on every training recording; report on the newest 15 % of the samples.

    The report's held-out part is the chronological end of the data. With a validation share
    (``config.val_fraction``, 0.15 by default) the training loop keeps that same newest part for
    early stopping only, so no gradient step sees it.
    """
    from nmes.identification import chronological_split, train

    series = [_at_model_ts(r, config.ts_s) for r in data.recordings]
    holdout = chronological_split(series, HOLDOUT_FRACTION)[1]
    return train(series, config, seed=seed, recording_ids=[str(i) for i in data.run_ids],
                 holdout=holdout, progress=progress)


def model_metrics(trained: TrainedModel, data_run_ids: Sequence[int]) -> dict[str, Any]:
    """What a model version stores as metrics: the report, how and on what it was trained."""
    metrics: dict[str, Any] = trained.report.to_dict() if trained.report is not None else {}
    metrics.update({"config": trained.config.name, "seed": trained.seed,
                    "train_s": trained.train_s, "n_runs": len(data_run_ids),
                    "holdout": f"newest {HOLDOUT_FRACTION:.0%} of the samples (chronological)"})
    return json_safe(metrics)


def store_model(db: Session, *, patient_id: int, trained: TrainedModel, run_ids: Sequence[int],
                job_id: int | None, actor_name: str = WORKER_ACTOR) -> ModelVersion:
    """Store a trained model with its lineage; a job's second attempt gets the first's."""
    if job_id is not None:
        existing = db.scalar(select(ModelVersion).where(ModelVersion.job_id == job_id))
        if existing is not None:
            return existing
    cfg = trained.config
    mv = modeling.create_model_version(
        db, patient_id=patient_id, weights=trained.to_bytes(), run_ids=run_ids,
        metrics=model_metrics(trained, run_ids), ts_s=cfg.ts_s, job_id=job_id,
        architecture=(f"NARX MLP m={cfg.pw_lags} n={cfg.angle_lags}, {cfg.hidden_units} tanh "
                      f"({cfg.name}, {cfg.objective})"))
    audit.record(db, actor=_actor(actor_name), action="create", resource="model_version",
                 resource_id=mv.id, patient_id=patient_id,
                 detail={"job_id": job_id, "run_ids": sorted(set(run_ids))})
    return mv


def train_patient_model(db: Session, *, patient_id: int, run_ids: Sequence[int] | None = None,
                        config: str | IdentificationConfig = "default", seed: int = 0,
                        ) -> ModelVersion:
    """Train and store a model from the patient's stored training data, in ``db``'s
    transaction (no job row; the workers use :func:`run_job`)."""
    from nmes.identification import resolve_config

    ids = list(run_ids) if run_ids is not None else training_run_ids(db, patient_id=patient_id)
    spec = JobSpec(None, "train_model", patient_id, None, {
        "run_ids": ids, "config": resolve_config(config).to_dict(), "seed": seed})
    mv_id = _train_step(InlineRunner(db), spec)
    return modeling.get_model_version(db, model_id=mv_id)


# --- tuning ------------------------------------------------------------------------------------

@dataclass
class TuningOutcome:
    """Ranked candidates (JSON-ready, with decimated simulated responses) and settings."""

    candidates: list[dict[str, Any]]
    settings: dict[str, Any] = field(default_factory=dict)


def tune_model(weights: bytes, *, reference: str, condition: str, pw0_us: float,
               pw_upper_us: float, preset: Any = FIRST_SESSION, seed: int = 0,
               progress: ProgressFn | None = None) -> TuningOutcome:
    """Run the IGA on a stored model (``ModelVersion.weights``) for one reference.

    ``preset`` is a preset name of :data:`nmes.tuning.PRESETS` or :class:`IgaSettings`.
    """
    from nmes.identification import TrainedModel
    from nmes.tuning import tune_iga

    model = TrainedModel.from_bytes(weights)
    result = tune_iga(model.narx, reference, condition, pw0_us=pw0_us, pw_upper_us=pw_upper_us,
                      preset=preset, seed=seed, progress=progress)
    candidates, settings = tuning_json(result)
    return TuningOutcome(candidates=candidates, settings=settings)


def tuning_json(result: IgaResult, *, trajectory_dt_s: float = TRAJECTORY_DT_S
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
    settings with the decimated time and reference; NaN and infinities are None.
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
    return candidates, json_safe(settings)


def store_tuning(db: Session, *, patient_id: int, session_id: int | None, target: str,
                 reference: str, outcome: TuningOutcome, model_version_id: int,
                 job_id: int | None, actor_name: str = WORKER_ACTOR) -> TuningResult:
    """Store the ranked candidates; a job's second attempt gets the first's.

    ``target "current"`` stores them for ``session_id``; ``"next"`` for the patient's next
    session: the open session after ``session_id`` if there is one, else none yet
    (:func:`attach_prepared_tuning` hands them to that session when it reaches tuning).
    """
    if job_id is not None:
        existing = db.scalar(select(TuningResult).where(TuningResult.job_id == job_id,
                                                        TuningResult.reference == reference))
        if existing is not None:
            return existing
    for_session = session_id if target == "current" else _next_open_session(db, patient_id,
                                                                            session_id)
    settings = dict(outcome.settings)
    if target == "next":
        settings["prepared_after_session_id"] = session_id
    tr = TuningResult(patient_id=patient_id, session_id=for_session, reference=reference,
                      candidates=outcome.candidates, settings=settings,
                      model_version_id=model_version_id, job_id=job_id)
    db.add(tr)
    db.flush()
    audit.record(db, actor=_actor(actor_name), action="create", resource="tuning_result",
                 resource_id=tr.id, patient_id=patient_id,
                 detail={"job_id": job_id, "reference": reference, "session_id": for_session})
    return tr


def _next_open_session(db: Session, patient_id: int, after_id: int | None) -> int | None:
    after = db.get(TherapySession, after_id) if after_id is not None else None
    stmt = select(TherapySession.id).where(TherapySession.patient_id == patient_id,
                                           TherapySession.state.in_(OPEN_SESSION_STATES))
    if after is not None:
        stmt = stmt.where(TherapySession.number > after.number)
    return db.scalar(stmt.order_by(TherapySession.number.desc()).limit(1))


def attach_prepared_tuning(db: Session, *, session: TherapySession) -> list[TuningResult]:
    """Give a session the gains prepared for it after the previous session closed.

    Takes the newest unattached tuning result per reference of the patient that was prepared
    after an earlier session of this patient; call it when a later session reaches tuning.
    """
    rows = db.scalars(select(TuningResult).where(
        TuningResult.patient_id == session.patient_id, TuningResult.session_id.is_(None))
        .order_by(TuningResult.id.desc())).all()
    earlier = set(db.scalars(select(TherapySession.id).where(
        TherapySession.patient_id == session.patient_id,
        TherapySession.number < session.number)))
    attached: dict[str, TuningResult] = {}
    for tr in rows:
        if tr.reference not in attached and tr.settings.get("prepared_after_session_id") in earlier:
            tr.session_id = session.id
            attached[tr.reference] = tr
    db.flush()
    return list(attached.values())


def tune_session_gains(db: Session, *, session_id: int, reference: str,
                       model_version_id: int | None = None, preset: str | None = None,
                       seed: int = 0) -> TuningResult:
    """Tune and store the gains of one reference of a session, in ``db``'s transaction."""
    session = get_or_404(db, TherapySession, session_id, "session")
    params = _tuning_params(db, session=session, params={
        "references": [reference], "model_version_id": model_version_id, "preset": preset,
        "seed": seed}, target="current")
    spec = JobSpec(None, "tune_gains", session.patient_id, session.id, params)
    tr_id = _tune_step(InlineRunner(db), spec, reference, int(params["model_version_id"]))
    return modeling.get_tuning_result(db, tuning_id=tr_id)


def prepare_session(db: Session, *, session_id: int, target: str | None = None,
                    config: str | IdentificationConfig | None = None) -> dict[str, Any]:
    """Train on all past data and tune both references, in ``db``'s transaction."""
    session = get_or_404(db, TherapySession, session_id, "session")
    params = _prepare_params(db, session=session, params={
        "target": target, "config": _config_dict(config)})
    return run_job(InlineRunner(db), JobSpec(None, "prepare_next_session", session.patient_id,
                                             session.id, params))


# --- queueing ----------------------------------------------------------------------------------

def enqueue(db: Session, *, kind: str, patient: Patient, requested_by_id: int | None,
            session_id: int | None = None, params: dict[str, Any] | None = None) -> Job:
    """Queue a job for the workers (same arguments as :func:`modeling.create_job`).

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


def on_run_finalized(db: Session, *, run: Run) -> Job | None:
    """Hook of :func:`runs.maybe_finalize`: a stored identification run starts the first-session
    preparation of its session (other runs start nothing)."""
    if (run.role != "identification" or run.kind != "identification" or run.session_id is None
            or run.status not in ("completed", "stopped") or run.n_samples <= 0):
        return None
    session = db.get(TherapySession, run.session_id)
    if session is None or session.state != "identification":
        return None
    return enqueue_first_session(db, session=session, requested_by_id=run.created_by_id)


def on_session_closed(db: Session, *, session: TherapySession) -> Job | None:
    """Hook of :func:`sessions.close`: prepare the next session if there is training data."""
    if not training_run_ids(db, patient_id=session.patient_id):
        return None
    return enqueue_next_session(db, session=session, requested_by_id=session.clinician_id)


def _insert_job(db: Session, *, kind: str, patient_id: int, session_id: int | None,
                requested_by_id: int | None, params: dict[str, Any]) -> Job:
    key = dedup_key(kind, patient_id, session_id, params)
    # a failed or cancelled job gives its identity up, so the same work can be queued again
    db.execute(update(Job).where(Job.dedup_key == key, Job.state.in_(("failed", "cancelled")))
               .values(dedup_key=None))
    from workers.dispatch import new_task_id, send_after_commit

    task_id = new_task_id()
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
        send_after_commit(db, job_id=job.id, task_id=task_id)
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
    from nmes.identification import IdentificationConfig, resolve_config

    if config is None:
        from workers.app import settings

        return settings().identification_config()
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
            "seed": int(seed) if seed is not None else _default_seed(session.id, mv.id)}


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
    return full


def _actor(name: str) -> audit.Actor:
    return audit.Actor(kind=WORKER_ACTOR, id=None, name=name)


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
