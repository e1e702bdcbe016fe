"""The work of a job: load what is stored, run the session pipeline, store what it gives.

A job row (queued by :mod:`backend.services.jobs`) says everything: the exact run ids, the
identification configuration, one seed, rho_min and the upper bound. :func:`run_job` trains
with :func:`nmes.pipeline.train_session_model` and tunes with :func:`nmes.pipeline.rank_gains`,
the functions the in-silico study runs, with the pipeline's one seeding rule
(:func:`nmes.pipeline.pipeline_seeds`): the clinic runs the pipeline the study measured.

The steps are written against :class:`JobRunner`, so that the Celery worker
(:class:`workers.attempt.JobAttempt`: leases, progress, cancellation, one transaction per step)
and a plain caller (:class:`InlineRunner`: the caller's session and transaction) share them.
Every step looks for what an earlier attempt of the same job stored before doing it again, and
the database refuses a second model version per job and a second tuning result per (job,
reference), so a retried or duplicated task stores each result once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import audit
from backend.errors import InvalidError
from backend.models import ModelVersion, TuningRecord
from backend.services import evidence, flows, jobs, modeling
from nmes import pipeline
from nmes.bayes.platform import SessionProposal, StoredRun, session_proposal
from nmes.identification import IdentificationConfig
from nmes.identification.ensemble import ENSEMBLE_MEMBERS, ModelEnsemble, supports_ensemble
from nmes.identification.training import WARM_START_EPOCHS
from nmes.trust import stored_evidence, stored_runs_box
from nmes.tuning import IgaSettings, TuningResult, preset_settings

T = TypeVar("T")
ProgressFn = Callable[[int, float], None]
WORKER_ACTOR = "worker"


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
        return {"model_version_id": _train_step(runner, spec)}
    loaded: dict[str, Any] = {}  # the evidence runs, loaded once for both references
    if spec.kind == "tune_gains":
        mv_id = int(spec.params["model_version_id"])
        ids = {ref: _tune_step(runner, spec, ref, mv_id, loaded)
               for ref in spec.params["references"]}
        return {"model_version_id": mv_id, "tuning_result_ids": ids}
    if spec.kind == "prepare_next_session":
        mv_id = _train_step(runner, spec)
        ids = {ref: _tune_step(runner, spec, ref, mv_id, loaded)
               for ref in spec.params["references"]}
        return {"model_version_id": mv_id, "tuning_result_ids": ids,
                "target": spec.params["target"]}
    raise InvalidError(f"job kind {spec.kind!r} is not run by the workers")


def _actor(runner: JobRunner) -> audit.Actor:
    return audit.Actor(kind=WORKER_ACTOR, id=None, name=runner.actor_name)


def _train_step(runner: JobRunner, spec: JobSpec) -> int:
    p = spec.params
    done = runner.read(lambda db: _model_of_job(db, spec.id))
    if done is not None:
        return done
    loaded = runner.read(lambda db: jobs.load_training_runs(db, patient_id=spec.patient_id,
                                                            run_ids=p["run_ids"]))
    history = [pipeline.HistoryRun(r.recording, r.role, str(r.run_id)) for r in loaded]
    config = IdentificationConfig.from_dict(p["config"])
    runner.phase("training", epochs=_expected_epochs(config), n_runs=len(history))
    # the pipeline's ensemble, or one model for a configuration it cannot train side by side
    members = ENSEMBLE_MEMBERS if supports_ensemble(config) else 1
    trained = pipeline.train_session_model(
        history, config=config, seed=pipeline.pipeline_seeds(int(p["seed"])).train,
        members=members, progress=runner.training_progress)
    runner.phase("storing model")
    run_ids = [r.run_id for r in loaded]
    mv = runner.store(lambda db: modeling.store_model(
        db, patient_id=spec.patient_id, trained=trained, run_ids=run_ids, job_id=spec.id,
        actor=_actor(runner)))
    return mv.id


def _tune_step(runner: JobRunner, spec: JobSpec, reference: str, model_version_id: int,
               loaded: dict[str, Any]) -> int:
    p = spec.params
    done = runner.read(lambda db: _tuning_of_job(db, spec.id, reference))
    if done is not None:
        return done
    weights = runner.read(lambda db: _model_weights(db, model_version_id, spec.patient_id))
    settings = IgaSettings(**p["iga"]) if p.get("iga") else preset_settings(p["preset"])
    runner.phase("tuning", reference=reference,
                 generations=settings.restarts * (settings.generations + settings.cga_generations))
    ensemble = ModelEnsemble.from_bytes(weights)
    seed = pipeline.pipeline_seeds(int(p["seed"])).tune[reference]
    own = _evidence(runner, spec, loaded)[0] if spec.params.get("bayes") else []
    result = pipeline.rank_gains(
        ensemble, reference=reference, condition=p["condition"],
        rho_min_us=float(p["pw0_us"]), pw_upper_us=float(p["pw_upper_us"]), preset=settings,
        seed=seed, box=stored_runs_box(own, reference),
        evidence=stored_evidence(own, reference), progress=runner.tuning_progress(reference))
    candidates, stored_settings = modeling.tuning_json(result)
    proposal = _propose_step(runner, spec, reference, ensemble, result, seed, loaded)
    if proposal is not None:
        candidates, stored_settings = modeling.with_proposal(candidates, stored_settings,
                                                             proposal)
    stored_settings.update({"preset": p["preset"], "model_version_id": model_version_id,
                            "target": p["target"], "pw0_us": p["pw0_us"],
                            "pw_upper_us": p["pw_upper_us"]})
    runner.phase("storing candidates", reference=reference)

    def store(db: Session) -> TuningRecord:
        tr = modeling.store_tuning(
            db, patient_id=spec.patient_id, session_id=spec.session_id, target=p["target"],
            reference=reference, candidates=candidates, settings=stored_settings,
            model_version_id=model_version_id, job_id=spec.id, actor=_actor(runner))
        flows.tuning_stored(db, record=tr)  # prepared gains that came after today's rho tests
        return tr

    return runner.store(store).id


def _propose_step(runner: JobRunner, spec: JobSpec, reference: str, ensemble: ModelEnsemble,
                  result: TuningResult, seed: int, loaded: dict[str, Any]
                  ) -> SessionProposal | None:
    """The Bayesian optimiser's proposal beside the IGA's candidates (docs/bayes.md), from the
    runs the job names (``params["bayes"]``; a job queued without them proposes nothing)."""
    p, b = spec.params, spec.params.get("bayes")
    if not b:
        return None
    runner.phase("proposing", reference=reference, own_runs=len(b["own_run_ids"]),
                 population_runs=len(b["population_run_ids"]))
    own, population = _evidence(runner, spec, loaded)
    return session_proposal(
        ensemble.narx, reference=reference, condition=p["condition"],
        pw0_us=float(p["pw0_us"]), pw_upper_us=float(p["pw_upper_us"]),
        session_index=int(b["session_index"]), own=own, population=population,
        model_candidates=[c.gains.as_tuple() for c in result.candidates], box=result.box,
        seed=seed)


def _evidence(runner: JobRunner, spec: JobSpec, loaded: dict[str, Any]
              ) -> tuple[list[StoredRun], list[StoredRun]]:
    """The evidence runs the job names (``params["bayes"]``): (the patient's, the clinic's
    population's), loaded once per job. The patient's runs also move the tuner's trust region
    (:func:`nmes.trust.stored_runs_box`)."""
    b = spec.params["bayes"]
    if "runs" not in loaded:
        loaded["runs"] = runner.read(lambda db: evidence.load_evidence(
            db, patient_id=spec.patient_id, own_ids=b["own_run_ids"],
            population_ids=b["population_run_ids"]))
    return loaded["runs"]


def _model_of_job(db: Session, job_id: int | None) -> int | None:
    if job_id is None:
        return None
    return db.scalar(select(ModelVersion.id).where(ModelVersion.job_id == job_id))


def _tuning_of_job(db: Session, job_id: int | None, reference: str) -> int | None:
    if job_id is None:
        return None
    return db.scalar(select(TuningRecord.id).where(TuningRecord.job_id == job_id,
                                                   TuningRecord.reference == reference))


def _model_weights(db: Session, model_version_id: int, patient_id: int) -> bytes:
    mv = db.get(ModelVersion, model_version_id)
    if mv is None or mv.patient_id != patient_id:
        raise InvalidError(f"model {model_version_id} is not a model of patient {patient_id}")
    return bytes(mv.weights)


def _expected_epochs(config: IdentificationConfig) -> int:
    if config.objective == "free_run":
        return WARM_START_EPOCHS + config.max_epochs
    return config.max_epochs
