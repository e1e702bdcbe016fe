"""One simulated session of the paper's protocol, and a subject's whole history of sessions.

Session k (0-based) of a virtual subject, on the knee's current day:

1. rho tests (4 s steps with 60 s rests), then the clinician's upper bound
   (:func:`~nmes.protocols.session_pw_upper_us`) and 3 min of rest;
2. the identification run (60 s healthy, 40 s SCI) and 3 min of rest: in the first session it
   is the model's data; in later sessions it is recorded only for the comparison of step 5
   (``compare_current_only``) and never joins the training data. In the first session the two
   closed-loop identification segments follow (:func:`nmes.protocols.closed_loop_segments`,
   10 s each with conservative gains, 3 min of rest after each): training data too;
3. and 4. the session pipeline (:func:`nmes.pipeline.prepare_session`, the one the clinic's
   workers run): an ensemble of models; session 1 trains on the identification runs; later
   sessions retrain on ALL
   past data selected by :func:`nmes.pipeline.training_runs` (the identification run of
   session 1 and every tuned-gain run, never an empirical-gain run); then the IGA
   (``first-session`` preset in session 1, ``later-session`` after) for the sine and the step
   reference; the clinician runs the recommended candidate (:func:`nmes.recommend.recommend`);
5. (later sessions, optional) a second model trained on this session's identification run
   only, tuned the same way: the comparison the paper left as future work;
6. four controlled runs separated by 3 min of rest, in the counterbalanced order of
   :func:`run_order`: both references with the tuned gains and with the session's empirical
   set. Before each tuned run, the current-only model's gains run on an exact copy of the knee
   (same state, same noise draws): a paired counterfactual that leaves the real session as it
   is; so do the yardstick's twins (the session's empirical set and the baselines,
   :data:`TWIN_SETS`) and, with ``ceiling``, the ceiling search (:mod:`nmes.study.yardstick`).
   The order's lead also alternates across individuals (:func:`order_lead`).

Every session is a plain function of its inputs and seeds: the same subject seed gives the
same outcome, serially or in a worker process.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from nmes.bayes import (
    Proposal,
    RunObservation,
    model_prior,
    observation,
    proposal_preferred,
    propose,
)
from nmes.control import RiseController, RiseGains
from nmes.identification import IdentificationReport, TrainedModel, evaluate
from nmes.identification.ensemble import ENSEMBLE_MEMBERS, ModelEnsemble
from nmes.metrics import RunMetrics, run_metrics
from nmes.pipeline import (
    FIRST_SESSION,
    LATER_SESSION,
    HistoryRun,
    PreparedSession,
    SessionRequest,
    prepare_session,
    training_runs,
)
from nmes.plant import Plant
from nmes.plant_families import build_plant
from nmes.protocols import (
    ControlledRun,
    IdentificationRun,
    RhoResult,
    closed_loop_segments,
    execute,
    run_rho_tests,
    session_pw_upper_us,
)
from nmes.recommend import recommended
from nmes.recordings import Recording
from nmes.simulation import closed_loop_cost, transient_s_of
from nmes.study.cohort import (
    REST_BETWEEN_RUNS_S,
    SubjectSpec,
    days_between_sessions,
    empirical_gains,
    session_seeds,
)
from nmes.study.prediction import ModelView, RankingCheck, ranking_check
from nmes.study.yardstick import (
    CEILING_CMAES_RUNS,
    POPULATION_SET,
    CeilingSearch,
    TwinSetup,
    ceiling_search,
)
from nmes.trust import best_safe_run
from nmes.tuning import (
    UNCERTAINTY_K,
    GainBox,
    TuningResult,
    preset_settings,
    run_iga,
    simulate_gains,
)

FloatArray = npt.NDArray[np.float64]

REFERENCES = ("sine", "step")
GAIN_SETS = ("tuned", "empirical")

ROLE_RHO_TEST = "rho_test"
ROLE_IDENTIFICATION = "identification"
ROLE_TUNED = "tuned"
ROLE_EMPIRICAL = "empirical"
ROLE_COMPARISON_IDENTIFICATION = "comparison_identification"
ROLE_COMPARISON_TUNED = "comparison_tuned"
ROLES = (ROLE_RHO_TEST, ROLE_IDENTIFICATION, ROLE_TUNED, ROLE_EMPIRICAL,
         ROLE_COMPARISON_IDENTIFICATION, ROLE_COMPARISON_TUNED)
"""Roles of a session's recordings. Only identification, tuned and empirical are history
(:attr:`SessionOutcome.history`); the comparison runs exist for the study's comparison only."""

TWIN_SETS = ("empirical", "best_empirical_so_far", "incumbent", "population_set")
"""The gain sets run on twins of the plant in the tuned run's state (issue 25's yardstick):
the session's empirical set (the paired comparison) and baselines (a), (b) and (c)."""

_RUN_ROLE = {"tuned": ROLE_TUNED, "empirical": ROLE_EMPIRICAL,
             "current_only": ROLE_COMPARISON_TUNED, "plant_oracle": "plant_oracle",
             "ceiling": "ceiling", **{f"twin_{t}": f"twin-{t}" for t in TWIN_SETS}}
"""Role (and name part) of a controlled run by gain set; all but the first two run on knee
copies."""

TUNERS = ("iga", "bayes")
"""Who picks a later session's tuned gains (:attr:`SessionOptions.tuner`)."""

KEPT_CANDIDATE_TRAJECTORIES = 3
"""Candidates per tuning whose simulated trajectories are kept (the rest keep gains and costs):
30 trajectories of 12,000 samples per tuning would dominate the memory of a whole study."""


@dataclass(frozen=True)
class SessionOptions:
    """Choices of the study that are not fixed by the paper's protocol.

    Attributes
    ----------
    identification_config : name (or object) passed to :func:`nmes.identification.train`.
    compare_current_only : in later sessions, also record an identification run and evaluate
        a model trained on it alone (the paper's future work).
    rest_s : rest between stimulated runs (s).
    run_s, identification_s : length of the controlled runs and of the identification run (s);
        default the protocol's (60 s / 30 s SCI, and 60 s / 40 s). Shorter runs are for tests
        and quick demos; the study uses the defaults.
    tuner : "iga" (the paper's: the IGA's best on the session's model) or "bayes": from the
        second session on, the tuned gains are :func:`nmes.bayes.propose`'s, from the
        subject's past tuned and empirical runs with the session's model as the prior (the
        IGA's candidates are among its candidates; docs/bayes.md).
    ranking_sets : with n > 0, before each tuned run the model's and the plant's J of n gain
        sets drawn in the tuning's box are compared (:mod:`nmes.study.prediction`; plant runs
        on copies of the plant); ``nmes study`` uses 30. 0 skips the check.
    ceiling : the yardstick's ceiling (``nmes study --oracle``): before each tuned run, the
        best by reported RMSE on twins of the plant in the tuned run's state of the tuned
        gains, the incumbent, every candidate the tuner returned and a CMA-ES search of
        ``ceiling_runs`` plant runs in SPEC 5's whole box
        (:func:`nmes.study.yardstick.ceiling_search`).
    ceiling_runs : the ceiling's CMA-ES budget (plant runs; the study uses 300).
    twins : run :data:`TWIN_SETS` on twins of the plant before each tuned run (the
        yardstick's paired comparison and baselines; 8 plant runs a session). Off for callers
        that want only the session (the web demo's seeding).
    plant_oracle : diagnostic (``nmes study --plant-iga``): also run the IGA
        (``first-session`` preset) with the plant itself as the model, on copies of the knee
        taken just before each tuned run, and run its best gains on such a copy. What the
        tuning would give with a perfect model: it separates the model's share of the
        tracking error from that of the objective and of the plant.
    closed_loop_segments : in the first session, the conservative closed-loop segments of
        :func:`nmes.protocols.closed_loop_segments` follow the identification run and join its
        training data (20 s more stimulation).
    ensemble_members : models the pipeline trains side by side; the tuner ranks gain sets by
        the members' mean cost + ``uncertainty_k`` x their std (:mod:`nmes.pipeline`).
    box : the gain box of the tuner and of the plant oracle for every session; None (the
        method): each reference's trust region in SPEC 5's box
        (:func:`nmes.pipeline.tuning_box`), moved by the subject's past runs.
    """

    identification_config: Any = "default"
    compare_current_only: bool = True
    rest_s: float = REST_BETWEEN_RUNS_S
    run_s: float | None = None
    identification_s: float | None = None
    plant_oracle: bool = False
    ceiling: bool = False
    ceiling_runs: int = CEILING_CMAES_RUNS
    twins: bool = True
    closed_loop_segments: bool = True
    ensemble_members: int = ENSEMBLE_MEMBERS
    box: GainBox | None = None
    uncertainty_k: float = UNCERTAINTY_K
    ranking_sets: int = 0
    tuner: str = "iga"

    def __post_init__(self) -> None:
        if self.tuner not in TUNERS:
            raise ValueError(f"unknown tuner {self.tuner!r}; expected one of {', '.join(TUNERS)}")


@dataclass(frozen=True)
class SessionRecording:
    """A recording of the session with its role (see :data:`ROLES`)."""

    recording: Recording
    role: str


@dataclass
class RunOutcome:
    """One controlled run: gains, the recorded run, its metrics and the model's simulation.

    ``simulated_angle_deg`` is the closed-loop simulation (reference path) of the session's
    model with the same gains, PW0 and upper bound, on the controller's time grid: the paper's
    "simulated vs real" comparison. ``order`` is the run's position in the session (0-3);
    counterfactual runs carry the order of the tuned run they shadow.
    """

    reference: str
    gain_set: str
    gains: RiseGains
    order: int
    recording: Recording
    metrics: RunMetrics
    simulated_angle_deg: FloatArray = field(repr=False)

    @property
    def simulated_rmse_deg(self) -> float:
        """RMSE of the model's simulation against the reference (deg), NaN if it diverged."""
        ref = self.recording.ref_deg
        return float(np.sqrt(np.mean((self.simulated_angle_deg - ref) ** 2)))


@dataclass
class CurrentOnlyComparison:
    """A model trained on this session's identification run only, and what its gains gave.

    ``model.report`` is computed on the session's real tuned runs (as for the past-data
    model); ``runs`` are the counterfactual runs of its gains on copies of the knee.
    """

    model: TrainedModel
    tuning: dict[str, TuningResult]
    gains: dict[str, RiseGains]
    runs: dict[str, RunOutcome]
    ensemble: ModelEnsemble | None = None


@dataclass
class SessionOutcome:
    """Everything one simulated session produced.

    Attributes
    ----------
    subject, condition, session_index : who and which session (0-based).
    days_since_previous : days since the previous session (None for the first).
    rho, pw_upper_us : rho test result and the clinician's upper bound (us).
    recordings : every recording of the session in time order, with its role.
    model : the first member of the ensemble used for tuning; ``model.report`` is its report
        on this session's tuned runs (recorded after it was trained: held out), ``fit_report``
        on its training data.
    ensemble : every model the tuner used (``model`` is its first member).
    tuning : IGA result per reference.
    tuned_gains, empirical : the gains run per reference, and the session's empirical set.
    runs : the four controlled runs in the order they were made.
    comparison : the current-only model (later sessions with ``compare_current_only``).
    oracle : per reference, the run of the gains the IGA finds on the plant itself (with
        ``plant_oracle``: the plant-IGA diagnostic), on a copy of the knee in the state of
        the real tuned run.
    twins : per reference, the runs of :data:`TWIN_SETS` on twins of the plant in the state
        of the real tuned run (the paired comparison and the baselines).
    ceiling : per reference, the ceiling search (with ``ceiling``), and ``ceiling_runs`` the
        run of its best gains on a twin.
    proposals : per reference, the Bayesian optimiser's proposal (``tuner="bayes"``, later
        sessions; empty otherwise); it gave the tuned gains where
        :func:`nmes.bayes.proposal_preferred`.
    ranking : per reference, the closed-loop ranking check (with ``ranking_sets``).
    elapsed_s : wall time of the session's computation (s); not part of the results.
    """

    subject: str
    condition: str
    session_index: int
    days_since_previous: int | None
    rho: RhoResult
    pw_upper_us: float
    recordings: list[SessionRecording]
    model: TrainedModel
    fit_report: IdentificationReport
    tuning: dict[str, TuningResult]
    tuned_gains: dict[str, RiseGains]
    empirical: RiseGains
    runs: list[RunOutcome]
    comparison: CurrentOnlyComparison | None
    oracle: dict[str, RunOutcome] | None = None
    proposals: dict[str, Proposal] = field(default_factory=dict)
    ranking: dict[str, RankingCheck] | None = None
    elapsed_s: float = 0.0
    ensemble: ModelEnsemble | None = None
    twins: dict[str, dict[str, RunOutcome]] = field(default_factory=dict)
    ceiling: dict[str, CeilingSearch] | None = None
    ceiling_runs: dict[str, RunOutcome] = field(default_factory=dict)
    individual_seed: int | None = None

    @property
    def label(self) -> str:
        """The session as in the paper's tables: i, ii, iii, iv, v."""
        return roman(self.session_index + 1)

    def run(self, reference: str, gain_set: str) -> RunOutcome:
        """The controlled run of ``reference`` with the ``gain_set`` ("tuned"/"empirical")."""
        for r in self.runs:
            if r.reference == reference and r.gain_set == gain_set:
                return r
        raise KeyError(f"no {gain_set} {reference} run in session {self.label}")

    @property
    def history(self) -> list[HistoryRun]:
        """What the session adds to the patient's history, in time order.

        The identification run of the first session, the tuned and the empirical runs; rho
        tests and comparison runs are not training material. Roles are those of
        :data:`nmes.pipeline.HISTORY_ROLES`, so :func:`~nmes.pipeline.training_runs`
        selects from it.
        """
        keep = (ROLE_IDENTIFICATION, ROLE_TUNED, ROLE_EMPIRICAL)
        return [HistoryRun(r.recording, r.role) for r in self.recordings if r.role in keep]

    def observations(self) -> dict[str, list[RunObservation]]:
        """The session's tuned and empirical runs as evidence for :mod:`nmes.bayes`, per
        reference."""
        out: dict[str, list[RunObservation]] = {ref: [] for ref in REFERENCES}
        for r in self.runs:
            out[r.reference].append(observation(
                r.recording, r.gains.as_tuple(), session_index=self.session_index,
                pw_upper_us=self.pw_upper_us, gain_set=r.gain_set))
        return out


def roman(n: int) -> str:
    """Lower-case roman numeral of 1 <= n < 40 (the paper's session labels)."""
    if not 1 <= n < 40:
        raise ValueError(f"session numbers run from 1 to 39, got {n}")
    tens, units = divmod(n, 10)
    ones = ["", "i", "ii", "iii", "iv", "v", "vi", "vii", "viii", "ix"]
    return "x" * tens + ones[units]


def order_lead(individual_seed: int) -> int:
    """0 or 1: shifts :func:`run_order`'s alternation per individual.

    The individual ``100 N + k`` (study seed N, subject k; :func:`~nmes.study.cohort.subject_seed`)
    gets ``(N + k - 1) % 2``: H1 of study seed 0 starts tuned-first, and every (subject,
    session) slot swaps its lead from one study seed to the next, so over an even number of
    study seeds (the design seeds 0-1, the evaluation seeds 2-9) each gain set goes first in
    exactly half of the sessions of each reference.
    """
    return (int(individual_seed) // 100 + int(individual_seed) % 100 - 1) % 2


def run_order(session_index: int, individual_seed: int | None = None) -> list[tuple[str, str]]:
    """The session's controlled runs as (reference, gain set), in order.

    Sine first, then step, as in the paper. The gain sets are counterbalanced (ABBA): in
    sessions i, iii, v sine runs tuned then empirical and step empirical then tuned; sessions
    ii, iv swap both. So in every session each gain set goes first once, and for each reference
    the first slot alternates between sessions: residual fatigue after the 3 min rest favours
    neither gain set. With ``individual_seed`` the alternation starts at
    :func:`order_lead` (the study passes it): exact balance over a pooled cohort.
    """
    if session_index < 0:
        raise ValueError(f"session_index must be >= 0, got {session_index}")
    lead = session_index + (0 if individual_seed is None else order_lead(individual_seed))
    first, second = ("tuned", "empirical") if lead % 2 == 0 else ("empirical", "tuned")
    return [("sine", first), ("sine", second), ("step", second), ("step", first)]


def _name(subject: str, session_index: int, role: str, reference: str | None = None) -> str:
    parts = [subject, f"s{session_index + 1}", role] + ([reference] if reference else [])
    return "-".join(parts)


def _slim(result: TuningResult, keep: int = KEPT_CANDIDATE_TRAJECTORIES) -> TuningResult:
    empty = np.empty(0)
    cands = [c if i < keep else replace(c, angle_deg=empty, pw_us=empty, angle_spread_deg=empty)
             for i, c in enumerate(result.candidates)]
    return replace(result, candidates=cands)


@dataclass
class _Context:
    knee: Plant
    subject: str
    condition: str
    session_index: int
    rho: RhoResult
    pw_upper_us: float
    options: SessionOptions
    recordings: list[SessionRecording] = field(default_factory=list)
    boxes: dict[str, GainBox] = field(default_factory=dict)
    """The tuner's box of each reference in this session (set once the pipeline has run)."""

    def record(self, recording: Recording, role: str) -> Recording:
        self.recordings.append(SessionRecording(recording, role))
        return recording

    def controlled(self, model: ModelEnsemble, reference: str, gain_set: str, gains: RiseGains,
                   order: int, *, knee: Plant | None = None,
                   simulated_angle_deg: FloatArray | None = None) -> RunOutcome:
        """One controlled run on ``knee`` (default: the session's knee, then a rest).

        ``simulated_angle_deg`` is the model's closed-loop response to these gains when the
        tuner has it already (its reference-path re-simulation); otherwise it is simulated.
        """
        on = self.knee if knee is None else knee
        role = _RUN_ROLE[gain_set]
        controller = RiseController(*gains.as_tuple(), pw0_us=self.rho.rho_min_us,
                                    pw_upper_us=self.pw_upper_us)
        rec = execute(ControlledRun(controller, reference, self.condition, self.options.run_s),
                      on, name=_name(self.subject, self.session_index, role, reference))
        if knee is None:
            self.record(rec, role)
            on.rest(self.options.rest_s)
        if simulated_angle_deg is None:
            simulated_angle_deg = simulate_gains(
                model.narx, gains.as_tuple(), reference, self.condition,
                pw0_us=self.rho.rho_min_us, pw_upper_us=self.pw_upper_us,
                duration_s=self.options.run_s, box=self.boxes.get(reference)).angle_deg[0]
        return RunOutcome(reference, gain_set, gains, order, rec,
                          run_metrics(reference, rec.t_s, rec.ref_deg, rec.angle_deg),
                          simulated_angle_deg)


def _prepare(history: Sequence[HistoryRun], ctx: _Context, preset: str, seed: int,
             evidence: Mapping[str, Sequence[RunObservation]] | None) -> PreparedSession:
    """The session pipeline on ``history`` (the clinic's), candidates slimmed for storage."""
    opts = ctx.options
    prepared = prepare_session(SessionRequest(
        history, ctx.condition, ctx.rho.rho_min_us, ctx.pw_upper_us, preset, seed,
        config=opts.identification_config, duration_s=opts.run_s,
        members=opts.ensemble_members, box=opts.box, uncertainty_k=opts.uncertainty_k,
        evidence=evidence))
    prepared.tuning = {ref: _slim(r) for ref, r in prepared.tuning.items()}
    return prepared


def _model_view(ctx: _Context, model: ModelEnsemble, reference: str) -> ModelView:
    """What the session's model says of gain sets (B, 4): the tuner's robust cost and the
    members' mean simulated RMSE."""
    def view(gains: FloatArray) -> tuple[FloatArray, FloatArray]:
        sim = simulate_gains(model.narx, gains, reference, ctx.condition,
                             pw0_us=ctx.rho.rho_min_us, pw_upper_us=ctx.pw_upper_us,
                             duration_s=ctx.options.run_s, box=ctx.boxes[reference],
                             uncertainty_k=ctx.options.uncertainty_k)
        return sim.cost, sim.mean_of("rmse_deg")
    return view


def _plant_oracle(ctx: _Context, model: ModelEnsemble, reference: str, order: int,
                  seed: int) -> RunOutcome:
    """IGA with the knee itself as the model: each gain set runs on a fresh copy of the knee."""
    transient_s = transient_s_of(reference)

    def cost(genes: FloatArray) -> FloatArray:
        out = []
        for g in np.atleast_2d(genes):
            rec = execute(ControlledRun(RiseController(*g, pw0_us=ctx.rho.rho_min_us,
                                                       pw_upper_us=ctx.pw_upper_us),
                                        reference, ctx.condition, ctx.options.run_s),
                          copy.deepcopy(ctx.knee))
            out.append(closed_loop_cost(rec.t_s, rec.ref_deg, rec.angle_deg,
                                        transient_s).cost[0])
        return np.array(out)

    genes, _costs = run_iga(cost, ctx.boxes[reference], preset_settings("first-session"),
                            np.random.default_rng(seed))
    return ctx.controlled(model, reference, "plant_oracle", RiseGains(*map(float, genes[0])),
                          order, knee=copy.deepcopy(ctx.knee))


def best_empirical_so_far(past: Sequence[RunObservation]) -> RiseGains | None:
    """Baseline (a): the empirical set of lowest RMSE among the patient's past empirical runs
    of one reference (NC runs count with their RMSE), or None before any."""
    emp = [o for o in past if o.gain_set == "empirical"]
    return RiseGains(*min(emp, key=lambda o: o.rmse_deg).gains) if emp else None


def _twin_runs(ctx: _Context, model: ModelEnsemble, reference: str, order: int,
               empirical: RiseGains, past: Sequence[RunObservation],
               ) -> dict[str, RunOutcome]:
    """The session's empirical set and baselines (a), (b), (c) on twins of the knee in the
    state of the real tuned run (``copy.deepcopy``: same state, same noise draws).

    Without a past empirical run (first session) baseline (a) is the session's set, the
    clinician's only one; without a past safe run, the incumbent (b) is too.
    """
    incumbent = best_safe_run(past)
    sets = {"empirical": empirical,
            "best_empirical_so_far": best_empirical_so_far(past) or empirical,
            "incumbent": RiseGains(*incumbent.gains) if incumbent is not None else empirical,
            "population_set": POPULATION_SET[reference]}
    state = copy.deepcopy(ctx.knee)
    return {name: ctx.controlled(model, reference, f"twin_{name}", gains, order,
                                 knee=copy.deepcopy(state))
            for name, gains in sets.items()}


def _ceiling(ctx: _Context, model: ModelEnsemble, reference: str, order: int,
             tuned: RiseGains, tuning: TuningResult, past: Sequence[RunObservation],
             seed: int) -> tuple[CeilingSearch, RunOutcome]:
    """The ceiling search of one tuned run, and its best gains' run on a twin."""
    state = copy.deepcopy(ctx.knee)
    incumbent = best_safe_run(past)
    search = ceiling_search(
        TwinSetup(reference, ctx.condition, ctx.rho.rho_min_us, ctx.pw_upper_us,
                  ctx.options.run_s), state,
        tuned=tuned.as_tuple(), incumbent=None if incumbent is None else incumbent.gains,
        candidates=[c.gains.as_tuple() for c in tuning.candidates],
        seed=seed + REFERENCES.index(reference), cmaes_runs=ctx.options.ceiling_runs)
    return search, ctx.controlled(model, reference, "ceiling", search.gains, order,
                                  knee=copy.deepcopy(state))


def _propose(ctx: _Context, ensemble: ModelEnsemble, tuning: dict[str, TuningResult],
             past: Mapping[str, Sequence[RunObservation]], seed: int) -> dict[str, Proposal]:
    """The Bayesian optimiser's gains per reference (prior: this session's ensemble, its
    spread the prior's uncertainty; the IGA's candidates among the candidates). A reference
    without a safe past run has none; each proposal carries its assessment of the IGA's pick
    (:func:`nmes.bayes.proposal_preferred` decides which is run, as in the clinic)."""
    out: dict[str, Proposal] = {}
    for i, ref in enumerate(REFERENCES):
        prior = model_prior(ensemble.narx, ref, ctx.condition, pw0_us=ctx.rho.rho_min_us,
                            pw_upper_us=ctx.pw_upper_us, duration_s=ctx.options.run_s)
        iga = np.array([c.gains.as_tuple() for c in tuning[ref].candidates])
        try:
            proposal = propose(past.get(ref, ()), prior, session_index=ctx.session_index,
                               box=tuning[ref].box, model_candidates=iga, seed=seed + i,
                               assess=iga[:1])
        except ValueError:  # no safe run to start from: the model's best stands
            continue
        out[ref] = proposal
    return out


def simulate_session(
    knee: Plant, *, subject: str, session_index: int,
    past_runs: Sequence[HistoryRun] = (), seed: int = 0,
    days_since_previous: int | None = None, options: SessionOptions | None = None,
    past_observations: Mapping[str, Sequence[RunObservation]] | None = None,
) -> SessionOutcome:
    """Run one session of the protocol on ``knee`` (see the module notes for the steps).

    Parameters
    ----------
    knee : the virtual patient, already on the session's day (the caller calls
        ``knee.next_session(days)`` between sessions); it is stimulated and rested here.
    subject : the subject's name (recording names start with it).
    session_index : 0 for the first session; later sessions need ``past_runs``.
    past_runs : the patient's history, every earlier session's runs in time order
        (concatenate :attr:`SessionOutcome.history`).
    seed : the subject's seed; the session's seeds derive from it and ``session_index``.
    days_since_previous : stored in the outcome.
    options : see :class:`SessionOptions`.
    past_observations : per reference, the subject's earlier controlled runs as evidence
        (concatenate :meth:`SessionOutcome.observations`): they move the tuner's trust
        region (:func:`nmes.pipeline.tuning_box`) and, with ``tuner="bayes"``, are the
        optimiser's data.

    Raises
    ------
    ValueError
        If a later session has no past data to train on.
    """
    started = time.perf_counter()
    opts = options or SessionOptions()
    condition = knee.condition
    seeds = session_seeds(seed, session_index)
    first = session_index == 0
    if not first and not training_runs(past_runs):
        raise ValueError(f"{subject} session {session_index + 1}: a later session trains on "
                         "past data, and past_runs holds no identification or tuned run")

    rho, rho_recs = run_rho_tests(knee, condition)
    ctx = _Context(knee, subject, condition, session_index, rho,
                   session_pw_upper_us(rho.rho_max_us), opts)
    for i, rec in enumerate(rho_recs):
        rec.name = _name(subject, session_index, f"{ROLE_RHO_TEST}{i + 1}")
        ctx.record(rec, ROLE_RHO_TEST)
    knee.rest(opts.rest_s)

    ident: Recording | None = None
    if first or opts.compare_current_only:
        role = ROLE_IDENTIFICATION if first else ROLE_COMPARISON_IDENTIFICATION
        ident = execute(IdentificationRun(rho.rho_min_us, rho.rho_max_us, condition,
                                          seeds["identification"],
                                          duration_s=opts.identification_s), knee,
                        name=_name(subject, session_index, role))
        ctx.record(ident, role)
        knee.rest(opts.rest_s)

    identification = [ident] if first and ident is not None else []
    if identification and opts.closed_loop_segments:
        for i, program in enumerate(closed_loop_segments(rho.rho_min_us, ctx.pw_upper_us,
                                                         condition)):
            identification.append(ctx.record(execute(program, knee, name=_name(
                subject, session_index, f"{ROLE_IDENTIFICATION}-closed-loop{i + 1}")),
                ROLE_IDENTIFICATION))
            knee.rest(opts.rest_s)

    preset = FIRST_SESSION if first else LATER_SESSION
    history = list(past_runs) + [HistoryRun(r, ROLE_IDENTIFICATION) for r in identification]
    prepared = _prepare(history, ctx, preset, seeds["pipeline"], past_observations)
    ensemble, tuning = prepared.model, prepared.tuning
    ctx.boxes.update({ref: r.box for ref, r in tuning.items()})
    model = ensemble.first
    train_recs = [r.recording for r in prepared.training]
    # the clinic's rule (nmes.recommend): the model's pick, the incumbent or the fallback
    picked = {ref: recommended(tuning[ref]) for ref in REFERENCES}
    tuned = {ref: picked[ref].gains for ref in REFERENCES}
    proposals: dict[str, Proposal] = {}
    if opts.tuner == "bayes" and not first:
        proposals = _propose(ctx, ensemble, tuning, past_observations or {},
                             seeds["pipeline"])
        tuned.update({ref: p.gains for ref, p in proposals.items() if proposal_preferred(p)})
    comparison = None
    if not first and ident is not None:
        # the same pipeline on this session's identification run alone
        current = _prepare([HistoryRun(ident, ROLE_IDENTIFICATION)], ctx, preset,
                           seeds["pipeline"], past_observations)
        comparison = CurrentOnlyComparison(
            current.model.first, current.tuning,
            {ref: current.tuning[ref].best.gains for ref in REFERENCES}, {}, current.model)

    emp = empirical_gains(session_index)
    runs: list[RunOutcome] = []
    oracle: dict[str, RunOutcome] | None = {} if opts.plant_oracle else None
    ranking: dict[str, RankingCheck] | None = {} if opts.ranking_sets > 0 else None
    ceiling: dict[str, CeilingSearch] | None = {} if opts.ceiling else None
    twins: dict[str, dict[str, RunOutcome]] = {}
    ceiling_runs: dict[str, RunOutcome] = {}
    for order, (ref, gain_set) in enumerate(run_order(session_index, seed)):
        if gain_set == "tuned" and ranking is not None:  # on copies: the session is unchanged
            ranking[ref] = ranking_check(
                _model_view(ctx, ensemble, ref), knee, reference=ref, condition=condition,
                rho_min_us=rho.rho_min_us, pw_upper_us=ctx.pw_upper_us, box=tuning[ref].box,
                seed=[seeds["oracle"], 3, REFERENCES.index(ref)], n_sets=opts.ranking_sets,
                duration_s=opts.run_s)
        if gain_set == "tuned" and oracle is not None:
            oracle[ref] = _plant_oracle(ctx, ensemble, ref, order, seeds["oracle"])
        if gain_set == "tuned" and comparison is not None and comparison.ensemble is not None:
            twin = copy.deepcopy(knee)  # same state and noise draws as the real tuned run
            comparison.runs[ref] = ctx.controlled(
                comparison.ensemble, ref, "current_only", comparison.gains[ref], order,
                knee=twin, simulated_angle_deg=comparison.tuning[ref].best.angle_deg)
        if gain_set == "tuned" and opts.twins:  # the yardstick's: the session is unchanged
            twins[ref] = _twin_runs(ctx, ensemble, ref, order, emp,
                                    (past_observations or {}).get(ref, ()))
            if ceiling is not None:
                ceiling[ref], ceiling_runs[ref] = _ceiling(
                    ctx, ensemble, ref, order, tuned[ref], tuning[ref],
                    (past_observations or {}).get(ref, ()), seeds["oracle"])
        if gain_set == "tuned":
            sim = (None if (ref in proposals and proposal_preferred(proposals[ref]))
                   or not picked[ref].angle_deg.size else picked[ref].angle_deg)
            runs.append(ctx.controlled(ensemble, ref, gain_set, tuned[ref], order,
                                       simulated_angle_deg=sim))
        else:
            runs.append(ctx.controlled(ensemble, ref, gain_set, emp, order))

    tuned_recs = [r.recording for r in runs if r.gain_set == "tuned"]
    model.report = evaluate(model, train_recs, tuned_recs)
    fit_report = evaluate(model, train_recs, train_recs)
    if comparison is not None and ident is not None:
        comparison.model.report = evaluate(comparison.model, [ident], tuned_recs)
    return SessionOutcome(
        subject=subject, condition=condition, session_index=session_index,
        days_since_previous=days_since_previous, rho=rho, pw_upper_us=ctx.pw_upper_us,
        recordings=ctx.recordings, model=model, fit_report=fit_report, tuning=tuning,
        tuned_gains=tuned, empirical=emp, runs=runs, comparison=comparison, oracle=oracle,
        proposals=proposals, ranking=ranking, elapsed_s=time.perf_counter() - started,
        ensemble=ensemble, twins=twins, ceiling=ceiling, ceiling_runs=ceiling_runs,
        individual_seed=int(seed),
    )


def simulate_subject(spec: SubjectSpec, seed: int | None = None, *,
                     options: SessionOptions | None = None, plant: str = "knee",
                     ) -> list[SessionOutcome]:
    """All sessions of one virtual subject, each at least 48 h after the previous one.

    Parameters
    ----------
    spec : the subject (condition, number of sessions, individual seed).
    seed : the individual's seed; default ``spec.seed``.
    options : see :class:`SessionOptions`.
    plant : the plant family or ``MODULE:FACTORY`` (:func:`nmes.plant_families.plant_factory`);
        the subject is ``factory(spec.condition, seed)``.

    Returns
    -------
    The sessions in order; the history of each feeds the training data of the next.
    """
    individual = spec.seed if seed is None else int(seed)
    knee = build_plant(plant, spec.condition, individual)
    days = days_between_sessions(individual, spec.sessions)
    outcomes: list[SessionOutcome] = []
    history: list[HistoryRun] = []
    evidence: dict[str, list[RunObservation]] = {ref: [] for ref in REFERENCES}
    for k in range(spec.sessions):
        gap = None if k == 0 else days[k - 1]
        if gap is not None:
            knee.next_session(gap)
        outcome = simulate_session(knee, subject=spec.name, session_index=k, past_runs=history,
                                   seed=individual, days_since_previous=gap, options=options,
                                   past_observations=evidence)
        history.extend(outcome.history)
        for ref, obs in outcome.observations().items():
            evidence[ref].extend(obs)
        outcomes.append(outcome)
    return outcomes
