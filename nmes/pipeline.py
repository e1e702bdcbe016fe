"""The session pipeline: from a patient's history to a trained model and ranked gains.

One function chain, used by the in-silico study (:mod:`nmes.study`) and meant for the
platform's workers (they load the recordings from the database and call it with plain
:class:`~nmes.recordings.Recording` objects; nothing here touches SQL, HTTP or Celery):

1. :func:`training_runs` selects the training data of a history (SPEC 2 and 4): every
   identification run and every tuned-gain run, in the order given (oldest first); never an
   empirical-gain run.
2. :func:`train_session_model` resamples them once to the model's Ts and trains an ensemble
   of :data:`~nmes.identification.ensemble.ENSEMBLE_MEMBERS` NARX models side by side
   (:func:`nmes.identification.ensemble.train_ensemble`). The newest :data:`HOLDOUT_FRACTION`
   of the model samples (chronological, SPEC 4) is held out: the training loop uses it for
   early stopping only (no gradient step sees it) and the report of the first member is
   computed on it, so every model has a report the moment it is trained.
3. :func:`rank_gains` runs the tuner (:func:`nmes.tuning.tune_iga`) on the ensemble for one
   reference, inside a **trust region** of SPEC 5's box (:func:`tuning_box`: around the
   protocol's conservative gains and the best gain set already run safely on the patient),
   ranking gain sets by the members' mean cost + k std (:func:`nmes.tuning.robust_cost`), and
   returns the ranked candidates with their uncertainty (docs/tuning.md), and the ONE
   recommendation rule (:func:`nmes.recommend.recommend`) says which to run: the model's
   pick, the incumbent, or the fallback known to be safe.

:func:`prepare_session` chains the three for the references of a session, with ONE seeding
rule (:func:`pipeline_seeds`): a single integer seed gives independent streams for training
and for the tuning of each reference. The same history, rho values, condition, preset and seed
give the same model and the same gains, in the study and in the clinic.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from nmes.bayes import RunObservation
from nmes.identification import IdentificationConfig, TrainedModel, chronological_split
from nmes.identification.config import resolve_config
from nmes.identification.dataset import resample
from nmes.identification.ensemble import (
    ENSEMBLE_MEMBERS,
    ModelEnsemble,
    ensemble_report,
    train_ensemble,
)
from nmes.recommend import extra_gains, recommend, recommended
from nmes.recordings import Recording
from nmes.trust import best_safe_run, tuning_box
from nmes.tuning import (
    UNCERTAINTY_K,
    GainBox,
    IgaSettings,
    TuningResult,
    keep_incumbent,
    tune_iga,
)

REFERENCES = ("sine", "step")
"""The references a session tunes, in the order of the paper."""

HISTORY_ROLES = ("identification", "tuned", "empirical")
"""Roles of a run in a patient's history: the identification excitation, a run with the tuned
gains, a run with an empirical gain set."""

TRAINING_ROLES = ("identification", "tuned")
"""The roles that are training data (the paper trains on data of the proposed method only)."""

HOLDOUT_FRACTION = 0.15
"""The newest share of the training samples kept for early stopping and the model's report."""

FIRST_SESSION, LATER_SESSION = "first-session", "later-session"

TrainingProgress = Callable[[int, float], None]
"""``progress(epoch, loss)``; raise from it to cancel training."""
TuningProgress = Callable[[str], Callable[[int, float], None]]
"""``progress(reference)`` returns the IGA callback ``(generation, best_cost)`` of a reference."""


@dataclass(frozen=True)
class HistoryRun:
    """One recording of a patient's history with its role.

    Attributes
    ----------
    recording : the samples (``t_s``, ``ref_deg``, ``angle_deg``, ``pw_us``), at any step no
        coarser than the model's Ts (controlled runs at 0.005 s, identification at 0.02 s).
    role : one of :data:`HISTORY_ROLES`.
    run_id : the id stored with a model trained on it (the platform's run id); default the
        recording's name.
    """

    recording: Recording
    role: str
    run_id: str = ""

    def __post_init__(self) -> None:
        if self.role not in HISTORY_ROLES:
            name = self.run_id or self.recording.name or "?"
            raise ValueError(f"run {name}: unknown role {self.role!r}; expected one of "
                             f"{', '.join(HISTORY_ROLES)}")

    @property
    def label(self) -> str:
        """The id stored with a model: ``run_id``, else the recording's name."""
        return self.run_id or self.recording.name


@dataclass(frozen=True)
class PipelineSeeds:
    """The seeds of one preparation: training and, per reference, tuning."""

    train: int
    tune: dict[str, int]


def pipeline_seeds(seed: int) -> PipelineSeeds:
    """Independent seeds of training and of each reference's tuning, from one seed.

    ``SeedSequence([seed, 11])``: the streams do not overlap, and the sine and the step get
    different IGA draws (the platform used to give both references the same seed).
    """
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    state = np.random.SeedSequence([int(seed), 11]).generate_state(1 + len(REFERENCES))
    values = [int(s) % (2**31 - 1) for s in state]
    return PipelineSeeds(values[0], dict(zip(REFERENCES, values[1:], strict=True)))


def training_runs(history: Sequence[HistoryRun]) -> list[HistoryRun]:
    """The training data of a history: identification and tuned-gain runs, in the given order.

    Empirical-gain runs are history but never training data (SPEC 2).
    """
    return [r for r in history if r.role in TRAINING_ROLES]


def at_model_ts(recording: Recording, ts_s: float) -> Recording:
    """A recording resampled to the model's Ts (the reference interpolated alongside), so a
    chronological cut counts model samples and every run weighs by its duration."""
    s = resample(recording, ts_s)
    t = float(recording.t_s[0]) + ts_s * np.arange(len(s), dtype=np.float64)
    return Recording(t_s=t, ref_deg=np.interp(t, recording.t_s, recording.ref_deg),
                     angle_deg=s.angle_deg, pw_us=s.pw_us, name=recording.name)


def train_session_model(history: Sequence[HistoryRun], *,
                        config: str | IdentificationConfig = "default", seed: int,
                        members: int = ENSEMBLE_MEMBERS,
                        progress: TrainingProgress | None = None) -> ModelEnsemble:
    """Train the patient's models on the training data of ``history`` (see the module notes).

    Parameters
    ----------
    history : the patient's runs, oldest first; only :func:`training_runs` are used.
    config : identification configuration (name in ``nmes.identification.CONFIGS`` or object).
    seed : torch's seed (:attr:`PipelineSeeds.train` in :func:`prepare_session`).
    members : models of the ensemble (1: a single model, any configuration).
    progress : training progress callback.

    Returns
    -------
    The ensemble; its ``recording_ids`` are the runs' labels, its ``report`` the first
    member's identification report on the newest :data:`HOLDOUT_FRACTION` of the samples
    (with the members' free-run RMSE there, ``free_run["members_max_rmse_deg"]``).

    Raises
    ------
    ValueError
        If the history holds no identification or tuned run.
    """
    runs = training_runs(history)
    if not runs:
        raise ValueError("no training data: the history holds no identification or tuned run")
    cfg = resolve_config(config)
    series = [at_model_ts(r.recording, cfg.ts_s) for r in runs]
    holdout = chronological_split(series, HOLDOUT_FRACTION)[1]
    ensemble = train_ensemble(series, cfg, seed=int(seed), members=members,
                              recording_ids=[r.label for r in runs], progress=progress)
    ensemble.report = ensemble_report(ensemble, series, holdout)
    return ensemble


def rank_gains(model: ModelEnsemble | TrainedModel, *, reference: str, condition: str,
               rho_min_us: float, pw_upper_us: float, preset: str | IgaSettings, seed: int,
               box: GainBox, duration_s: float | None = None,
               uncertainty_k: float = UNCERTAINTY_K,
               evidence: Sequence[RunObservation] = (),
               progress: Callable[[int, float], None] | None = None) -> TuningResult:
    """The tuner's ranked gain candidates of one reference on ``model`` (an ensemble).

    ``rho_min_us`` is PW0 of the controlled run, ``pw_upper_us`` the session's upper bound;
    ``preset`` :data:`FIRST_SESSION`, :data:`LATER_SESSION` or explicit IGA settings;
    ``box`` the gain box (the method: :meth:`SessionRequest.box_of`, the trust region of
    :func:`tuning_box`); ``duration_s`` the run length (default the condition's);
    ``uncertainty_k`` the k of the members' mean + k std; ``evidence`` the patient's past
    controlled runs of the reference (:class:`nmes.bayes.RunObservation`). Candidates are
    ranked on the float64 reference path, best first, each with its simulated response and
    uncertainty; the patient's best safe run (:func:`nmes.trust.best_safe_run`) stays first
    unless the models predict a clear gain over it (:func:`nmes.tuning.keep_incumbent`).
    Then :func:`nmes.recommend.recommend` says which candidate to run
    (``settings["recommendation"]``: the model's pick, the incumbent or the fallback, which
    it appends to the candidates when it is not the incumbent).
    """
    incumbent = best_safe_run(evidence)
    # without a best run so far the recommendation judges the fallback and its probe sets:
    # simulated in the tuner's reference pass (one pass costs about as much as B gain sets)
    extra = extra_gains(box, int(seed)) if incumbent is None else None
    result = tune_iga(model.narx, reference, condition, pw0_us=float(rho_min_us),
                      pw_upper_us=float(pw_upper_us), preset=preset, seed=int(seed),
                      duration_s=duration_s, box=box,
                      uncertainty_k=uncertainty_k, progress=progress, extra_gains=extra)
    if incumbent is not None:
        result = keep_incumbent(result, model.narx, incumbent.gains, incumbent.rmse_deg,
                                pw0_us=float(rho_min_us), pw_upper_us=float(pw_upper_us),
                                duration_s=duration_s)
    return recommend(result, model.narx, pw0_us=float(rho_min_us),
                     pw_upper_us=float(pw_upper_us), duration_s=duration_s)


@dataclass(frozen=True)
class SessionRequest:
    """What preparing a session needs.

    Attributes
    ----------
    history : the patient's runs, oldest first (first session: its identification run).
    condition : "healthy" or "sci".
    rho_min_us, pw_upper_us : the session's rho_min (PW0) and upper bound (us); None trains
        only (no rho tests yet).
    preset : IGA preset (:data:`FIRST_SESSION` in a patient's first session).
    seed : the one seed of the preparation (:func:`pipeline_seeds`).
    config : identification configuration.
    references : the references to tune.
    duration_s : controlled-run length (default the condition's).
    members : models of the ensemble; uncertainty_k : k of the robust cost
        (:func:`nmes.tuning.robust_cost`).
    box : the tuner's gain box for every reference; None (the method): each reference's
        :func:`tuning_box` of ``evidence``.
    evidence : per reference, the patient's past controlled runs as
        :class:`nmes.bayes.RunObservation` (tuned and empirical); they move the trust region.
    """

    history: Sequence[HistoryRun]
    condition: str
    rho_min_us: float | None
    pw_upper_us: float | None
    preset: str | IgaSettings
    seed: int
    config: str | IdentificationConfig = "default"
    references: Sequence[str] = REFERENCES
    duration_s: float | None = None
    members: int = ENSEMBLE_MEMBERS
    box: GainBox | None = None
    uncertainty_k: float = UNCERTAINTY_K
    evidence: Mapping[str, Sequence[RunObservation]] | None = None

    def box_of(self, reference: str) -> GainBox:
        """The tuner's gain box of ``reference``: :attr:`box`, else the trust region of the
        reference's evidence (:func:`tuning_box`; the first session's without any)."""
        if self.box is not None:
            return self.box
        return tuning_box((self.evidence or {}).get(reference, ()))

    def __post_init__(self) -> None:
        unknown = [r for r in self.references if r not in REFERENCES]
        if unknown:
            raise ValueError(f"unknown reference(s) {unknown}; expected sine and/or step")
        if (self.rho_min_us is None) != (self.pw_upper_us is None):
            raise ValueError("rho_min_us and pw_upper_us go together (both or neither)")
        if self.rho_min_us is not None and self.pw_upper_us is not None and not (
                0 < self.rho_min_us < self.pw_upper_us):
            raise ValueError(f"need 0 < rho_min_us < pw_upper_us, got {self.rho_min_us} "
                             f"and {self.pw_upper_us}")


@dataclass
class PreparedSession:
    """The pipeline's output: the models, what they were trained on, ranked gains per reference."""

    model: ModelEnsemble
    training: list[HistoryRun]
    tuning: dict[str, TuningResult]
    seeds: PipelineSeeds

    def best_gains(self) -> dict[str, tuple[float, float, float, float]]:
        """The top-ranked (alpha1, alpha2, ks, beta) per tuned reference."""
        return {ref: r.best.gains.as_tuple() for ref, r in self.tuning.items()}

    def recommended_gains(self) -> dict[str, tuple[float, float, float, float]]:
        """The recommended (alpha1, alpha2, ks, beta) per tuned reference
        (:func:`nmes.recommend.recommended`)."""
        return {ref: recommended(r).gains.as_tuple() for ref, r in self.tuning.items()}


def prepare_session(request: SessionRequest, *,
                    training_progress: TrainingProgress | None = None,
                    tuning_progress: TuningProgress | None = None) -> PreparedSession:
    """Train on the history and tune every requested reference (see the module notes).

    Raises
    ------
    ValueError
        If the history has no training data.
    """
    seeds = pipeline_seeds(request.seed)
    model = train_session_model(request.history, config=request.config, seed=seeds.train,
                                members=request.members, progress=training_progress)
    tuning: dict[str, TuningResult] = {}
    if request.rho_min_us is not None and request.pw_upper_us is not None:
        for ref in (r for r in REFERENCES if r in request.references):
            tuning[ref] = rank_gains(
                model, reference=ref, condition=request.condition,
                rho_min_us=request.rho_min_us, pw_upper_us=request.pw_upper_us,
                preset=request.preset, seed=seeds.tune[ref], duration_s=request.duration_s,
                box=request.box_of(ref),
                uncertainty_k=request.uncertainty_k,
                evidence=(request.evidence or {}).get(ref, ()),
                progress=tuning_progress(ref) if tuning_progress is not None else None)
    return PreparedSession(model, training_runs(request.history), tuning, seeds)
