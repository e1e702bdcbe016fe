"""Tuning the RISE gains on a patient's NARX model: the paper's IGA and CMA-ES beside it (SPEC 5).

The improved genetic algorithm (Arcolezi et al., CoDIT 2019; EAAI 2021) in three stages:

(I) **pre-processing**: a box of gain bounds consistent with RISE's stability conditions
    (:data:`DEFAULT_BOX`: alpha1 in [0.5, 4], alpha2 in [1, 5], ks in [15, 40], beta in [1, 8],
    narrower than SPEC 5's suggestion :data:`SPEC_BOX` on the in-silico study's evidence);
    every individual ever created stays inside it.
(II) **fast GA**: a random population of Np; each generation draws 2 parents by binary
    tournament, crosses them over in the middle (genes alpha1, alpha2 | ks, beta), mutates one
    gene of each child with probability Mr by a small or a medium step scaled to the box (then
    absolute value and reflection into the box), and the 2 children replace the 2 worst
    individuals. The best individual of each of the Ng generations joins the real initial
    population (RIP).
(III) **complete GA** on the RIP: duplicates removed (and the RIP topped up with the fast GA's
    best distinct individuals to Ng, so that Ng candidates come out as in the paper), then Ng
    generations of the same operators, where a child replaces the current worst only if it is
    unique and better than it. k restarts of (II) + (III).

The cost (:func:`tuning_cost`) is SPEC 5's J = RMSE + transient RMSE, plus a PW-variation
term for runs that track, and, for runs the model says never track, a distance to the box's
centre instead of J (robustness to model error; docs/tuning.md).

Every generation's children are simulated as one batch on the fast path of
:mod:`nmes.simulation`; the candidates returned are re-simulated on the float64 reference path,
which gives the costs and trajectories shown and stored, and the final ranking.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from nmes import paper
from nmes.control import DEFAULT_TAU_S, DEFAULT_TS_S, RiseGains
from nmes.narx import NarxMlp
from nmes.references import Condition, Reference
from nmes.simulation import (
    NON_TRACKING_COST,
    ClosedLoopResult,
    CostBreakdown,
    result_cost,
    simulate_closed_loop,
    simulate_closed_loop_models,
    transient_s_of,
)

FloatArray = npt.NDArray[np.float64]
ProgressCallback = Callable[[int, float], None]

GAIN_NAMES = paper.GAIN_NAMES
DUPLICATE_TOL = 1e-3
"""Two gain sets are duplicates when every gene differs by at most this fraction of the box."""

CANDIDATE_SEPARATION = 0.03
"""Two candidates are one choice for the clinician when every gain differs by less than this
fraction of the paper's range of that gain (:data:`nmes.paper.TUNED_GAIN_RANGES`): the IGA
returns candidates at least this far apart where the gains it evaluated allow, and the tuning
page merges closer ones."""

PAPER_GAIN_WIDTH = np.array([paper.TUNED_GAIN_RANGES[k][1] - paper.TUNED_GAIN_RANGES[k][0]
                             for k in GAIN_NAMES])
"""Width of the paper's range of each gain (alpha1, alpha2, ks, beta)."""


def gain_separation(genes: npt.ArrayLike, others: npt.ArrayLike) -> FloatArray:
    """How far ``genes`` lies from each row of ``others``: the largest gain difference, as a
    fraction of that gain's :data:`PAPER_GAIN_WIDTH` (one value per row; empty if no row)."""
    rows = np.asarray(others, dtype=np.float64).reshape(-1, 4)
    diff = np.abs(rows - np.asarray(genes, dtype=np.float64)) / PAPER_GAIN_WIDTH
    return np.asarray(diff.max(axis=1) if rows.size else np.empty(0))


def is_separate(genes: npt.ArrayLike, kept: npt.ArrayLike) -> bool:
    """Whether ``genes`` is a choice of its own beside every row of ``kept``
    (:data:`CANDIDATE_SEPARATION`)."""
    return bool(np.all(gain_separation(genes, kept) >= CANDIDATE_SEPARATION))


@dataclass(frozen=True)
class GainBox:
    """Bounds of the four gains (alpha1, alpha2, ks, beta): the IGA's pre-processing stage."""

    lower: tuple[float, float, float, float]
    upper: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != (4,) or hi.shape != (4,):
            raise ValueError("a gain box needs 4 lower and 4 upper bounds")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo > 0)
                and np.all(hi > lo)):
            raise ValueError(f"gain box bounds must be finite with 0 < lower < upper, got "
                             f"{self.lower} / {self.upper}")

    @property
    def lo(self) -> FloatArray:
        """Lower bounds as an array."""
        return np.asarray(self.lower, dtype=np.float64)

    @property
    def hi(self) -> FloatArray:
        """Upper bounds as an array."""
        return np.asarray(self.upper, dtype=np.float64)

    @property
    def width(self) -> FloatArray:
        """Upper minus lower bounds."""
        return self.hi - self.lo

    def sample(self, rng: np.random.Generator, n: int) -> FloatArray:
        """``n`` gain sets drawn uniformly in the box, shape (n, 4)."""
        return self.lo + rng.random((n, 4)) * self.width

    def contains(self, genes: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Whether each row of ``genes`` lies in the box (bounds included)."""
        g = np.atleast_2d(np.asarray(genes, dtype=np.float64))
        return np.all((g >= self.lo) & (g <= self.hi), axis=1)

    def reflect(self, genes: npt.ArrayLike) -> FloatArray:
        """Mirror genes that left the box back in at the bound they crossed (then clip)."""
        g = np.asarray(genes, dtype=np.float64).copy()
        g = np.where(g > self.hi, 2 * self.hi - g, g)
        g = np.where(g < self.lo, 2 * self.lo - g, g)
        return np.clip(g, self.lo, self.hi)

    def to_dict(self) -> dict[str, list[float]]:
        """``{gain: [lower, upper]}``."""
        return {n: [lo, hi] for n, lo, hi in zip(GAIN_NAMES, self.lower, self.upper, strict=True)}


SPEC_BOX = GainBox(lower=(0.5, 1.0, 15.0, 1.0), upper=(5.0, 7.0, 80.0, 8.0))
"""SPEC 5's suggested box: alpha1 > 1/2 and alpha2 > 1 (RISE conditions), ks and beta spanning
the paper's tuned gains (ks 20-77, beta 1.0-5.5) with margin."""

DEFAULT_BOX = GainBox(lower=(0.5, 1.0, 15.0, 1.0), upper=(4.0, 5.0, 40.0, 8.0))
"""The box the tuner uses by default: SPEC 5's lower bounds, upper bounds alpha1 4, alpha2 5,
ks 40 (SPEC: 5, 7, 80). On the in-silico study (docs/tuning.md) the identified models rank gain
sets almost at random on the knee, and the top of SPEC's box is where the IGA found the model's
errors to exploit: gains that oscillate on the knee (about 1 Hz) that the model says track well.
Within this box a random gain set already tracks better than the empirical sets."""

TRUST_RADIUS = 0.3
"""Half-width (L-infinity, in widths of :data:`SPEC_BOX`) of the trust region around a gain
set already run safely on the patient (:func:`trust_region`). docs/tuning.md: how it was
chosen."""


def trust_region(centres: Sequence[Sequence[float]], *, radius: float = TRUST_RADIUS,
                 within: GainBox = SPEC_BOX) -> GainBox:
    """The tuner's box: every gain set within ``radius`` of a centre, inside ``within``.

    The smallest box (the IGA needs one box) that holds the L-infinity ball of ``radius``
    widths of ``within`` around each centre, clipped to ``within``. The centres are gain sets
    that already ran safely on this patient (:func:`nmes.pipeline.trust_centres`): the tuner
    may move away from what the patient tolerated by about ``radius`` per session, not jump
    to a corner of SPEC 5's box that only the model vouches for.

    Parameters
    ----------
    centres : (n, 4) gain sets (alpha1, alpha2, ks, beta), n >= 1.
    radius : half-width in box widths, in (0, 1].
    within : the box the region never leaves (SPEC 5's).

    Raises
    ------
    ValueError
        If there is no centre, a centre is not 4 finite positive gains, or the radius is
        outside (0, 1].
    """
    c = np.asarray(centres, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] < 1 or c.shape[1] != 4:
        raise ValueError("a trust region needs at least one centre of 4 gains")
    if not (np.all(np.isfinite(c)) and np.all(c > 0)):
        raise ValueError(f"trust-region centres must be finite positive gains, got {c.tolist()}")
    if not (math.isfinite(radius) and 0 < radius <= 1):
        raise ValueError(f"radius must lie in (0, 1], got {radius}")
    lo = np.clip(c.min(axis=0) - radius * within.width, within.lo, within.hi)
    hi = np.clip(c.max(axis=0) + radius * within.width, within.lo, within.hi)
    # a centre outside ``within`` (an imported gain set) must not give an empty box
    hi = np.maximum(hi, lo + 1e-6 * within.width)
    return GainBox(lower=tuple(float(x) for x in lo),  # type: ignore[arg-type]
                   upper=tuple(float(x) for x in hi))  # type: ignore[arg-type]


NON_TRACKING_CENTRE_WEIGHT_DEG = 10.0
"""Among gain sets that never track on the model, each unit of :func:`centre_distance` costs
this much (deg): the tuner then prefers the box's centre."""

UNCERTAIN_SPREAD_DEG = 3.0
"""Above this mean spread (deg) of the ensemble's simulated responses a candidate is flagged
``uncertain``: the models disagree about what these gains do to the knee."""

UNCERTAINTY_K = 0.0
"""k of the ensemble's robust cost mean + k x std: 0, the members' mean cost (docs/study.md,
"The members' mean cost": measured on the VirtualKnee family, checked on HillKnee; k = 1
before). The mean still carries each member's non-tracking penalty, and the trust region and
the incumbent rule keep the tuner where the patient's runs are; the members' spread is still
shown and flagged (``uncertain``)."""

PW_VARIATION_WEIGHT_DEG = 10.0
"""Weight of the PW-variation term of the tuning cost (deg per unit of
:func:`pw_variation_per_s`): a controller that sweeps its whole PW range once a second
(about 2 per second) pays about 20 deg, a smooth sine tracker (about 0.1-0.2) 1-2 deg."""


@dataclass(frozen=True)
class IgaSettings:
    """Parameters of the IGA.

    Attributes
    ----------
    population : Np, size of the fast GA's random population (>= 2).
    mutation_rate : Mr, probability that a child has one gene mutated.
    generations : Ng, generations of the fast GA = size of the RIP = candidates returned.
    restarts : k, runs of fast GA + complete GA.
    complete_generations : generations of the complete GA (default: Ng).
    small_step, medium_step : mutation step bounds as fractions of the box width; a mutation
        draws one of the two with equal probability, then a step uniform in +-that bound.
    """

    population: int
    mutation_rate: float
    generations: int
    restarts: int = 1
    complete_generations: int | None = None
    small_step: float = 0.05
    medium_step: float = 0.2

    def __post_init__(self) -> None:
        if self.population < 2 or self.generations < 1 or self.restarts < 1:
            raise ValueError("IGA needs population >= 2, generations >= 1 and restarts >= 1")
        if not 0.0 <= self.mutation_rate <= 1.0:
            raise ValueError(f"mutation_rate must be in [0, 1], got {self.mutation_rate}")
        if self.complete_generations is not None and self.complete_generations < 0:
            raise ValueError("complete_generations must be >= 0")
        if not 0 < self.small_step <= self.medium_step <= 1:
            raise ValueError("need 0 < small_step <= medium_step <= 1")

    @property
    def cga_generations(self) -> int:
        """Generations of the complete GA."""
        return self.generations if self.complete_generations is None else self.complete_generations

    @property
    def evaluation_budget(self) -> int:
        """Closed-loop simulations one IGA run makes (every child is simulated)."""
        return self.restarts * (self.population + 2 * self.generations
                                + 2 * self.cga_generations)


PRESETS: dict[str, IgaSettings] = {
    "first-session": IgaSettings(population=8, mutation_rate=0.5, generations=6, restarts=1),
    "later-session": IgaSettings(population=10, mutation_rate=0.3, generations=30, restarts=1),
}
"""The paper's settings: first session (time-critical) and later sessions (offline)."""


def preset_settings(preset: str | IgaSettings) -> IgaSettings:
    """Settings of a named preset (or the settings themselves)."""
    if isinstance(preset, IgaSettings):
        return preset
    if preset not in PRESETS:
        raise ValueError(f"unknown IGA preset {preset!r}; known: {', '.join(PRESETS)}")
    return PRESETS[preset]


# --- objective -------------------------------------------------------------------------------

def pw_variation_per_s(t_s: npt.ArrayLike, pw_us: npt.ArrayLike, pw_upper_us: float,
                       ) -> FloatArray:
    """Total variation of the PW per second of run, as a fraction of the upper bound.

    sum_k |PW[k] - PW[k-1]| / (duration x PW_upper), per row of ``pw_us`` (B, N): 0 for a
    constant PW, about 2 for a PW that sweeps 0 -> bound -> 0 once a second.
    """
    t = np.asarray(t_s, dtype=np.float64)
    pw = np.atleast_2d(np.asarray(pw_us, dtype=np.float64))
    if pw.shape[1] != t.size or t.size < 2:
        raise ValueError("pw_us rows and t_s must have one length of at least 2 samples")
    if not pw_upper_us > 0:
        raise ValueError(f"pw_upper_us must be > 0, got {pw_upper_us}")
    duration_s = float(t[-1] - t[0])
    return np.asarray(np.sum(np.abs(np.diff(pw, axis=1)), axis=1) / (duration_s * pw_upper_us))


@dataclass(frozen=True)
class TuningCost:
    """The tuner's cost of each run: SPEC 5's J (with its penalties) + the PW-variation term.

    Attributes
    ----------
    cost : (B,) what the tuner minimises: ``breakdown.cost + weight x pw_variation_per_s``
        for a run that tracks (comes within the band at least once); an unstable run costs
        :data:`nmes.simulation.UNSTABLE_COST`, a non-tracking one
        :data:`nmes.simulation.NON_TRACKING_COST` + J, or + the centre distance term when a
        box is given (:func:`tuning_cost`).
    breakdown : SPEC 5's J = RMSE + transient RMSE and its penalties (nmes.simulation).
    pw_variation_per_s : (B,) see :func:`pw_variation_per_s`.
    """

    cost: FloatArray
    breakdown: CostBreakdown
    pw_variation_per_s: FloatArray


def centre_distance(genes: npt.ArrayLike, box: GainBox) -> FloatArray:
    """Distance of each gain set to the box's centre, in box widths: 0 at the centre, 1 at a
    corner (the box scaled to [0, 1]^4)."""
    g = np.atleast_2d(np.asarray(genes, dtype=np.float64))
    return np.asarray(np.sqrt(np.sum(((g - box.lo) / box.width - 0.5) ** 2, axis=1)))


def tuning_cost(result: ClosedLoopResult, transient_s: float, pw_upper_us: float,
                pw_variation_weight: float = PW_VARIATION_WEIGHT_DEG,
                box: GainBox | None = None) -> TuningCost:
    """Cost of simulated runs: J (SPEC 5) + ``pw_variation_weight`` x PW variation.

    The added term penalises PW chattering, which the identified models do not predict well
    (they are trained on slowly varying PW): on the virtual knee, gain sets that chatter on the
    model oscillate (docs/tuning.md). Only runs that track pay it.

    A run that never tracks on the model costs NON_TRACKING_COST + J (SPEC 5's penalty); with
    ``box``, NON_TRACKING_COST + :data:`NON_TRACKING_CENTRE_WEIGHT_DEG` x
    :func:`centre_distance` instead: when the model says a reference is out of reach, its J
    does not rank gain sets on the knee (docs/tuning.md), and the tuner falls back on moderate
    gains. ``pw_variation_weight = 0`` and no ``box`` give SPEC 5's J alone.
    """
    if not (math.isfinite(pw_variation_weight) and pw_variation_weight >= 0):
        raise ValueError(f"pw_variation_weight must be finite and >= 0, got "
                         f"{pw_variation_weight}")
    breakdown = result_cost(result, transient_s)
    tv = pw_variation_per_s(result.t_s, result.pw_us, pw_upper_us)
    # Only runs that track pay for their PW's variation: when the model says no gain set comes
    # within the band (e.g. a weak SCI knee's model below the step), the smoothness term would
    # otherwise favour the most timid gains, which then never reach the reference.
    cost = np.where(breakdown.tracking, breakdown.cost + pw_variation_weight * tv,
                    breakdown.cost)
    if box is not None:
        fallback = NON_TRACKING_COST + NON_TRACKING_CENTRE_WEIGHT_DEG * centre_distance(
            result.gains, box)
        cost = np.where(~breakdown.tracking & ~breakdown.unstable, fallback, cost)
    return TuningCost(cost=cost, breakdown=breakdown, pw_variation_per_s=tv)


class Objective:
    """Tuning cost of gain sets on one model (or an ensemble) and one reference, with a counter.

    The cost is :func:`tuning_cost`: SPEC 5's J plus ``pw_variation_weight`` x the PW variation
    (non-tracking runs ranked by their distance to the centre of ``box`` when one is given).
    With an ensemble of K models every gain set is simulated on each, and the tuner minimises
    :func:`robust_cost` of the K costs: their mean + ``uncertainty_k`` x their standard
    deviation, so that gain sets the models disagree on (where the data say little) rank
    below those they agree are good. Calling it simulates a batch on the fast path and returns
    the costs; :meth:`resimulate` runs the float64 reference path for what is shown or stored.
    """

    def __init__(
        self, model: NarxMlp | Sequence[NarxMlp], reference: Reference | str,
        condition: Condition | str = Condition.HEALTHY, *, pw0_us: float, pw_upper_us: float,
        ts_s: float = DEFAULT_TS_S, tau_s: float = DEFAULT_TAU_S, duration_s: float | None = None,
        pw_variation_weight: float = PW_VARIATION_WEIGHT_DEG, box: GainBox | None = None,
        uncertainty_k: float = UNCERTAINTY_K,
    ) -> None:
        self.models = as_models(model)
        self.model = self.models[0]
        self.box = box
        self.reference = Reference(reference).value
        self.condition = Condition(condition).value
        self.transient_s = transient_s_of(self.reference)
        self.pw_upper_us = float(pw_upper_us)
        self.pw_variation_weight = float(pw_variation_weight)
        if not (math.isfinite(uncertainty_k) and uncertainty_k >= 0):
            raise ValueError(f"uncertainty_k must be finite and >= 0, got {uncertainty_k}")
        self.uncertainty_k = float(uncertainty_k)
        self.sim_kwargs: dict[str, Any] = dict(
            condition=self.condition, pw0_us=pw0_us, pw_upper_us=pw_upper_us, ts_s=ts_s,
            tau_s=tau_s, duration_s=duration_s)
        self.evaluations = 0
        self.reference_evaluations = 0

    def _cost(self, result: ClosedLoopResult) -> TuningCost:
        return tuning_cost(result, self.transient_s, self.pw_upper_us, self.pw_variation_weight,
                           self.box)

    def __call__(self, genes: npt.ArrayLike) -> FloatArray:
        """Fast-path costs of the rows of ``genes`` (B, 4): robust over the ensemble."""
        g = np.atleast_2d(np.asarray(genes, dtype=np.float64))
        costs = np.stack([self._cost(simulate_closed_loop(
            m, g, self.reference, fast=True, **self.sim_kwargs)).cost for m in self.models])
        self.evaluations += g.shape[0]
        return robust_cost(costs, self.uncertainty_k)

    def resimulate(self, genes: npt.ArrayLike) -> EnsembleSimulation:
        """Reference-path trajectories and costs of the rows of ``genes`` on every model."""
        g = np.atleast_2d(np.asarray(genes, dtype=np.float64))
        results = simulate_closed_loop_models(self.models, g, self.reference, **self.sim_kwargs)
        self.reference_evaluations += g.shape[0]
        return EnsembleSimulation(results, [self._cost(r) for r in results],
                                  self.uncertainty_k)


def simulate_gains(
    model: NarxMlp | Sequence[NarxMlp], gains: npt.ArrayLike, reference: Reference | str,
    condition: Condition | str = Condition.HEALTHY, *, pw0_us: float, pw_upper_us: float,
    duration_s: float | None = None, box: GainBox | None = None,
    pw_variation_weight: float = PW_VARIATION_WEIGHT_DEG, uncertainty_k: float = UNCERTAINTY_K,
) -> EnsembleSimulation:
    """Gain sets (B, 4) simulated on the reference path of every model, with the tuner's
    costs: what the tuner would say of these gains (``nmes simulate``, the study's
    simulated-vs-real responses)."""
    objective = Objective(model, reference, condition, pw0_us=pw0_us, pw_upper_us=pw_upper_us,
                          duration_s=duration_s, pw_variation_weight=pw_variation_weight,
                          box=box, uncertainty_k=uncertainty_k)
    return objective.resimulate(gains)


def as_models(model: NarxMlp | Sequence[NarxMlp]) -> list[NarxMlp]:
    """One model or an ensemble (a non-empty sequence of models), as a list."""
    models = [model] if isinstance(model, NarxMlp) else list(model)
    if not models or not all(isinstance(m, NarxMlp) for m in models):
        raise ValueError("the tuner needs a NarxMlp or a non-empty sequence of NarxMlp models")
    return models


def robust_cost(costs: npt.ArrayLike, uncertainty_k: float = UNCERTAINTY_K) -> FloatArray:
    """mean + k x std over the models (axis 0) of (K, B) costs; the cost itself for K = 1."""
    c = np.atleast_2d(np.asarray(costs, dtype=np.float64))
    return np.asarray(c.mean(axis=0) + uncertainty_k * c.std(axis=0))


@dataclass(frozen=True)
class EnsembleSimulation:
    """Reference-path runs of B gain sets on K models, their costs, and the ensemble's view.

    ``angle_deg`` is the members' mean response (NaN where every member diverged),
    ``angle_spread_deg`` their standard deviation per tick (0 for one model);
    ``cost`` the robust cost, ``cost_mean`` and ``cost_std`` its parts.
    """

    results: list[ClosedLoopResult]
    costs: list[TuningCost]
    uncertainty_k: float

    @property
    def t_s(self) -> FloatArray:
        """Controller instants (s)."""
        return self.results[0].t_s

    @property
    def ref_deg(self) -> FloatArray:
        """The reference (deg)."""
        return self.results[0].ref_deg

    def _stack(self, attr: str) -> FloatArray:
        return np.stack([getattr(c, attr) if attr == "pw_variation_per_s"
                         else getattr(c.breakdown, attr) for c in self.costs])

    @property
    def cost_each(self) -> FloatArray:
        """(K, B) tuning costs per model."""
        return np.stack([c.cost for c in self.costs])

    @property
    def cost(self) -> FloatArray:
        """(B,) the robust cost (what the tuner ranks by)."""
        return robust_cost(self.cost_each, self.uncertainty_k)

    @property
    def angle_deg(self) -> FloatArray:
        """(B, N) the members' mean simulated angle (deg)."""
        stacked = np.stack([r.angle_deg for r in self.results])
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.asarray(np.nanmean(stacked, axis=0))

    @property
    def angle_spread_deg(self) -> FloatArray:
        """(B, N) standard deviation of the members' simulated angle (deg)."""
        stacked = np.stack([r.angle_deg for r in self.results])
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.asarray(np.nanstd(stacked, axis=0))

    @property
    def pw_us(self) -> FloatArray:
        """(B, N) the first member's PW (the members' PWs differ with their responses)."""
        return self.results[0].pw_us

    def mean_of(self, attr: str) -> FloatArray:
        """(B,) a cost term (``rmse_deg``, ``transient_rmse_deg``, ``pw_variation_per_s``)
        averaged over the members (NaN if one diverged)."""
        return np.asarray(np.mean(self._stack(attr), axis=0))


# --- results ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Candidate:
    """One ranked gain set with its reference-path simulation.

    ``cost`` is the tuner's cost (:func:`tuning_cost`, robust over an ensemble: the ranking),
    ``rmse_deg`` and ``transient_rmse_deg`` the two terms of SPEC 5's J, ``pw_variation_per_s``
    the added term's measure (NaN when unknown), ``fast_cost`` the fast path's cost; all
    averaged over the ensemble's members. The uncertainty: ``cost_mean`` and ``cost_std`` over
    the members, ``spread_deg`` the members' mean disagreement on the response (the time mean
    of ``angle_spread_deg``, their standard deviation per tick); 0 for a single model.
    ``angle_deg`` is the members' mean response; ``member_rmse_deg`` each member's simulated
    RMSE (NaN where it diverged). ``source`` says where a candidate that the tuner did not
    find comes from: "incumbent" (:func:`keep_incumbent`), "fallback"
    (:func:`nmes.recommend.recommend`); empty for the tuner's own.
    """

    gains: RiseGains
    cost: float
    rmse_deg: float
    transient_rmse_deg: float
    fast_cost: float
    t_s: FloatArray = field(repr=False)
    angle_deg: FloatArray = field(repr=False)
    pw_us: FloatArray = field(repr=False)
    pw_variation_per_s: float = math.nan
    cost_mean: float = math.nan
    cost_std: float = 0.0
    spread_deg: float = 0.0
    angle_spread_deg: FloatArray = field(default_factory=lambda: np.empty(0), repr=False)
    members: int = 1
    member_rmse_deg: tuple[float, ...] = ()
    source: str = ""

    @property
    def uncertain(self) -> bool:
        """Whether the models disagree about this gain set: their response spread is above
        :data:`UNCERTAIN_SPREAD_DEG` (a warning for the clinician)."""
        return bool(self.spread_deg > UNCERTAIN_SPREAD_DEG)

    @property
    def tracks(self) -> bool:
        """Whether the simulated knee came within the tracking band of the reference (a
        non-tracking or unstable run costs at least :data:`NON_TRACKING_COST`)."""
        return bool(self.cost < NON_TRACKING_COST)

    def to_dict(self, *, trajectories: bool = False) -> dict[str, Any]:
        """JSON-ready dict; the trajectories (lists, NaN as null) only when asked."""
        d: dict[str, Any] = {
            "gains": dict(zip(GAIN_NAMES, self.gains.as_tuple(), strict=True)),
            "cost": _finite_or_none(self.cost),
            "tracks": self.tracks,
            "rmse_deg": _finite_or_none(self.rmse_deg),
            "transient_rmse_deg": _finite_or_none(self.transient_rmse_deg),
            "fast_cost": _finite_or_none(self.fast_cost),
            "pw_variation_per_s": _finite_or_none(self.pw_variation_per_s),
            "members": self.members,
            "cost_mean": _finite_or_none(self.cost_mean),
            "cost_std": _finite_or_none(self.cost_std),
            "spread_deg": _finite_or_none(self.spread_deg),
            "uncertain": self.uncertain,
            "member_rmse_deg": [_finite_or_none(v) for v in self.member_rmse_deg],
        }
        if self.source:
            d["source"] = self.source
        if trajectories:
            d["angle_deg"] = [_finite_or_none(v) for v in self.angle_deg.tolist()]
            d["pw_us"] = self.pw_us.tolist()
            if self.angle_spread_deg.size:
                d["angle_spread_deg"] = [_finite_or_none(v)
                                         for v in self.angle_spread_deg.tolist()]
        return d


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class TuningResult:
    """Ranked candidates of one tuning (best first) and how they were found.

    ``evaluations`` counts fast-path closed-loop simulations (the optimiser's budget),
    ``reference_evaluations`` the re-simulations on the reference path.
    ``fast_cost_max_rel_diff`` is the largest relative difference between the fast-path and the
    reference-path cost over the candidates (a check of the fast path, see nmes.simulation).
    ``extra`` are gain sets the caller asked to have simulated in the candidates' reference
    pass (:func:`tune_iga`'s ``extra_gains``: the recommendation's fallback and probe sets),
    in the given order; not candidates, not ranked.
    """

    optimizer: str
    reference: str
    condition: str
    seed: int
    candidates: list[Candidate]
    evaluations: int
    reference_evaluations: int
    elapsed_s: float
    t_s: FloatArray = field(repr=False)
    ref_deg: FloatArray = field(repr=False)
    box: GainBox = DEFAULT_BOX
    settings: dict[str, Any] = field(default_factory=dict)
    fast_cost_max_rel_diff: float = 0.0
    extra: list[Candidate] = field(default_factory=list, repr=False)

    @property
    def best(self) -> Candidate:
        """The top-ranked candidate."""
        return self.candidates[0]

    def to_dict(self, *, trajectories: bool = False) -> dict[str, Any]:
        """JSON-ready dict of the result; trajectories (t_s, ref_deg, per candidate) if asked."""
        d: dict[str, Any] = {
            "optimizer": self.optimizer, "reference": self.reference,
            "condition": self.condition, "seed": self.seed, "settings": self.settings,
            "box": self.box.to_dict(), "evaluations": self.evaluations,
            "reference_evaluations": self.reference_evaluations,
            "elapsed_s": self.elapsed_s, "fast_cost_max_rel_diff": self.fast_cost_max_rel_diff,
            "candidates": [c.to_dict(trajectories=trajectories) for c in self.candidates],
        }
        if trajectories:
            d["t_s"] = self.t_s.tolist()
            d["ref_deg"] = self.ref_deg.tolist()
        return d


# --- genetic operators -----------------------------------------------------------------------

def tournament(costs: FloatArray, rng: np.random.Generator, size: int = 2,
               exclude: int | None = None) -> int:
    """Index of the best of ``size`` individuals drawn at random (without ``exclude``)."""
    pool = np.arange(costs.size) if exclude is None else np.delete(np.arange(costs.size), exclude)
    drawn = rng.choice(pool, size=min(size, pool.size), replace=False)
    return int(drawn[np.argmin(costs[drawn])])


def select_parents(costs: FloatArray, rng: np.random.Generator) -> tuple[int, int]:
    """Two distinct parents, each the winner of a binary tournament."""
    first = tournament(costs, rng)
    return first, tournament(costs, rng, exclude=first)


def crossover(parent1: FloatArray, parent2: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Single-point crossover in the middle: (alpha1, alpha2) of one, (ks, beta) of the other."""
    child1 = np.concatenate((parent1[:2], parent2[2:]))
    child2 = np.concatenate((parent2[:2], parent1[2:]))
    return child1, child2


def mutate(genes: FloatArray, box: GainBox, rate: float, rng: np.random.Generator,
           small_step: float = 0.05, medium_step: float = 0.2) -> FloatArray:
    """With probability ``rate``, move one random gene by a small or medium step.

    The step is uniform in +-(small_step or medium_step) x the gene's box width; the result is
    made positive (absolute value, as in the paper) and reflected back into the box.
    """
    g = np.asarray(genes, dtype=np.float64).copy()
    if rng.random() < rate:
        i = int(rng.integers(4))
        bound = small_step if rng.random() < 0.5 else medium_step
        g[i] = abs(g[i] + bound * box.width[i] * rng.uniform(-1.0, 1.0))
        g = box.reflect(g)
    return g


def is_duplicate(genes: FloatArray, population: FloatArray, box: GainBox) -> bool:
    """Whether ``genes`` equals a row of ``population`` within :data:`DUPLICATE_TOL` of the box."""
    if population.size == 0:
        return False
    diff = np.abs(np.atleast_2d(population) - genes) / box.width
    return bool(np.any(np.all(diff <= DUPLICATE_TOL, axis=1)))


def unique_rows(genes: FloatArray, costs: FloatArray,
                box: GainBox) -> tuple[FloatArray, FloatArray]:
    """Rows of ``genes`` without duplicates, best cost first (keeps the first of equal ones)."""
    order = np.argsort(costs, kind="stable")
    keep: list[int] = []
    for i in order:
        if not is_duplicate(genes[i], genes[keep], box):
            keep.append(int(i))
    return genes[keep].copy(), costs[keep].copy()


def replace_two_worst(population: FloatArray, costs: FloatArray, children: FloatArray,
                      child_costs: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Fast GA replacement: the children take the places of the 2 worst, unconditionally."""
    pop, c = population.copy(), costs.copy()
    worst = np.argsort(c, kind="stable")[-len(children):]
    pop[worst] = children
    c[worst] = child_costs
    return pop, c


def accept_children(population: FloatArray, costs: FloatArray, children: FloatArray,
                    child_costs: FloatArray, box: GainBox) -> tuple[FloatArray, FloatArray, int]:
    """Complete GA replacement: a child replaces the current worst if unique and better.

    Returns the new population, its costs and the number of children accepted.
    """
    pop, c = population.copy(), costs.copy()
    accepted = 0
    for child, cost in zip(children, child_costs, strict=True):
        worst = int(np.argmax(c))
        if cost < c[worst] and not is_duplicate(child, pop, box):
            pop[worst], c[worst] = child, cost
            accepted += 1
    return pop, c, accepted


def _offspring(population: FloatArray, costs: FloatArray, box: GainBox, settings: IgaSettings,
               rng: np.random.Generator) -> FloatArray:
    i, j = select_parents(costs, rng)
    children = crossover(population[i], population[j])
    return np.stack([mutate(c, box, settings.mutation_rate, rng, settings.small_step,
                            settings.medium_step) for c in children])


# --- the IGA ---------------------------------------------------------------------------------

Evaluate = Callable[[FloatArray], FloatArray]


class _Generations:
    """Counts generations across stages and restarts and reports them to ``progress``."""

    def __init__(self, progress: ProgressCallback | None) -> None:
        self.progress = progress
        self.count = 0

    def done(self, best_cost: float) -> None:
        self.count += 1
        if self.progress is not None:
            self.progress(self.count, float(best_cost))


def fast_ga(evaluate: Evaluate, box: GainBox, settings: IgaSettings, rng: np.random.Generator,
            generations: _Generations | None = None,
            ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Stage (II). Returns the RIP (genes, costs) and the final population (genes, costs)."""
    gens = generations or _Generations(None)
    pop = box.sample(rng, settings.population)
    costs = evaluate(pop)
    rip_genes, rip_costs = [], []
    for _ in range(settings.generations):
        children = _offspring(pop, costs, box, settings, rng)
        pop, costs = replace_two_worst(pop, costs, children, evaluate(children))
        best = int(np.argmin(costs))
        rip_genes.append(pop[best].copy())
        rip_costs.append(costs[best])
        gens.done(costs[best])
    return np.array(rip_genes), np.array(rip_costs), pop, costs


def complete_ga(evaluate: Evaluate, population: FloatArray, costs: FloatArray, box: GainBox,
                settings: IgaSettings, rng: np.random.Generator,
                generations: _Generations | None = None) -> tuple[FloatArray, FloatArray]:
    """Stage (III) on a duplicate-free population; returns it after the complete GA."""
    gens = generations or _Generations(None)
    pop, c = population.copy(), costs.copy()
    if pop.shape[0] < 2:
        return pop, c  # nothing to cross over: the fast GA converged to one gain set
    for _ in range(settings.cga_generations):
        children = _offspring(pop, c, box, settings, rng)
        pop, c, _n = accept_children(pop, c, children, evaluate(children), box)
        gens.done(float(np.min(c)))
    return pop, c


def real_initial_population(rip_genes: FloatArray, rip_costs: FloatArray, final_genes: FloatArray,
                            final_costs: FloatArray, box: GainBox, size: int,
                            ) -> tuple[FloatArray, FloatArray]:
    """The RIP without duplicates, topped up to ``size`` with the fast GA's best distinct ones."""
    genes, costs = unique_rows(rip_genes, rip_costs, box)
    for i in np.argsort(final_costs, kind="stable"):
        if genes.shape[0] >= size:
            break
        if not is_duplicate(final_genes[i], genes, box):
            genes = np.vstack((genes, final_genes[i]))
            costs = np.append(costs, final_costs[i])
    return genes, costs


def run_iga(evaluate: Evaluate, box: GainBox, settings: IgaSettings, rng: np.random.Generator,
            progress: ProgressCallback | None = None) -> tuple[FloatArray, FloatArray]:
    """All k restarts of (II) + (III) on any objective; returns up to Ng distinct finalists.

    The finalists are the complete GA's final populations (of every restart), ranked, kept
    only where they are choices of their own (:func:`distinct_finalists`); the best other
    gain sets the IGA evaluated fill the list, so that the clinician sees Ng distinct
    candidates as in the paper.
    """
    gens = _Generations(progress)
    seen_g: list[FloatArray] = []
    seen_c: list[FloatArray] = []

    def recorded(genes: FloatArray) -> FloatArray:
        costs = evaluate(genes)
        seen_g.append(np.atleast_2d(genes))
        seen_c.append(costs)
        return costs

    final_g, final_c = [], []
    for _ in range(settings.restarts):
        rip_g, rip_c, fin_g, fin_c = fast_ga(recorded, box, settings, rng, gens)
        pop, c = real_initial_population(rip_g, rip_c, fin_g, fin_c, box, settings.generations)
        pop, c = complete_ga(recorded, pop, c, box, settings, rng, gens)
        final_g.append(pop)
        final_c.append(c)
    return distinct_finalists(unique_rows(np.vstack(final_g), np.concatenate(final_c), box),
                              unique_rows(np.vstack(seen_g), np.concatenate(seen_c), box),
                              settings.generations, box)


def distinct_finalists(finalists: tuple[FloatArray, FloatArray],
                       evaluated: tuple[FloatArray, FloatArray], n: int,
                       box: GainBox) -> tuple[FloatArray, FloatArray]:
    """Up to ``n`` candidates, best cost first, each a choice of its own (:func:`is_separate`).

    The GA's final populations converge, so most finalists are near-copies of the best: the
    finalists are taken best first, skipping any too close to one already kept, then the other
    gain sets the IGA evaluated fill the list the same way; only when the box holds too few
    separate ones (a tiny box) do plain non-duplicates make up the ``n``.
    """
    kept_g: list[FloatArray] = []
    kept_c: list[float] = []
    pools = (finalists, evaluated)
    for accept in (lambda g: is_separate(g, kept_g),
                   lambda g: not is_duplicate(g, np.asarray(kept_g).reshape(-1, 4), box)):
        for genes, costs in pools:
            for i in np.argsort(costs, kind="stable"):
                if len(kept_g) >= n:
                    break
                if accept(genes[i]):
                    kept_g.append(genes[i])
                    kept_c.append(float(costs[i]))
    order = np.argsort(np.asarray(kept_c), kind="stable")
    return np.asarray(kept_g)[order], np.asarray(kept_c)[order]


def tune_iga(
    model: NarxMlp | Sequence[NarxMlp], reference: Reference | str,
    condition: Condition | str = Condition.HEALTHY,
    *, pw0_us: float, pw_upper_us: float, preset: str | IgaSettings = "first-session",
    seed: int = 0, progress: ProgressCallback | None = None, box: GainBox = DEFAULT_BOX,
    ts_s: float = DEFAULT_TS_S, tau_s: float = DEFAULT_TAU_S, duration_s: float | None = None,
    pw_variation_weight: float = PW_VARIATION_WEIGHT_DEG, uncertainty_k: float = UNCERTAINTY_K,
    extra_gains: npt.ArrayLike | None = None,
) -> TuningResult:
    """Tune the RISE gains of ``model`` for one reference with the IGA.

    Parameters
    ----------
    model : the patient's NARX model, or an ensemble of models (a sequence): every gain set is
        then simulated on each and ranked by :func:`robust_cost` of their costs.
    reference, condition : the reference to track ("sine" or "step") and the patient condition.
    pw0_us, pw_upper_us : rho_min (initial PW) and the session's upper bound (us).
    preset : "first-session", "later-session" or explicit :class:`IgaSettings`.
    seed : seed of the numpy Generator; the same seed gives the same result.
    progress : called as ``progress(generation, best_cost)`` after every generation; an
        exception raised inside it propagates and so cancels the tuning.
    box : bounds of the gains (stage I); :data:`DEFAULT_BOX` (narrower than
        :data:`SPEC_BOX`, see its note).
    ts_s, tau_s, duration_s : controller sample time, derivative filter constant, run length
        (default: the condition's run length).
    pw_variation_weight : weight of the PW-variation term of the cost (:func:`tuning_cost`);
        0 gives SPEC 5's J alone.
    uncertainty_k : k of the ensemble's cost mean + k x std (no effect for one model).
    extra_gains : (B, 4) gain sets to simulate in the candidates' reference pass, returned
        in :attr:`TuningResult.extra` (the recommendation's fallback and probe sets).

    Returns
    -------
    TuningResult with up to Ng distinct candidates, ranked on the reference path.
    """
    settings = preset_settings(preset)
    start = time.perf_counter()
    objective = Objective(model, reference, condition, pw0_us=pw0_us, pw_upper_us=pw_upper_us,
                          ts_s=ts_s, tau_s=tau_s, duration_s=duration_s,
                          pw_variation_weight=pw_variation_weight, box=box,
                          uncertainty_k=uncertainty_k)
    genes, costs = run_iga(objective, box, settings, np.random.default_rng(seed), progress)
    meta = {"preset": preset if isinstance(preset, str) else None,
            "population": settings.population, "mutation_rate": settings.mutation_rate,
            "generations": settings.generations, "restarts": settings.restarts,
            "complete_generations": settings.cga_generations}
    return _finalise("iga", objective, genes, costs, seed, box, meta, start, extra_gains)


def _candidates(sim: EnsembleSimulation, genes: FloatArray,
                fast_costs: FloatArray) -> list[Candidate]:
    """One :class:`Candidate` per row of ``genes`` from its reference-path simulation ``sim``
    (in the rows' order)."""
    cost, each = sim.cost, sim.cost_each
    angle, spread = sim.angle_deg, sim.angle_spread_deg
    rmse, rmse_tr = sim.mean_of("rmse_deg"), sim.mean_of("transient_rmse_deg")
    tv = sim.mean_of("pw_variation_per_s")
    member_rmse = sim._stack("rmse_deg")
    k = each.shape[0]
    return [
        Candidate(gains=RiseGains(*(float(v) for v in genes[i])), cost=float(cost[i]),
                  rmse_deg=float(rmse[i]), transient_rmse_deg=float(rmse_tr[i]),
                  fast_cost=float(fast_costs[i]), t_s=sim.t_s, angle_deg=angle[i],
                  pw_us=sim.pw_us[i], pw_variation_per_s=float(tv[i]),
                  cost_mean=float(np.mean(each[:, i])), cost_std=float(np.std(each[:, i])),
                  spread_deg=float(np.nanmean(spread[i])) if k > 1 else 0.0,
                  angle_spread_deg=spread[i] if k > 1 else np.empty(0), members=k,
                  member_rmse_deg=tuple(float(v) for v in member_rmse[:, i]))
        for i in range(genes.shape[0])
    ]


def _finalise(optimizer: str, objective: Objective, genes: FloatArray, fast_costs: FloatArray,
              seed: int, box: GainBox, settings: dict[str, Any], start: float,
              extra_gains: npt.ArrayLike | None = None) -> TuningResult:
    """Re-simulate the finalists (and ``extra_gains``, in the same pass: the reference path's
    cost is per tick, hardly per gain set) on the reference path and rank them by that cost."""
    extra = (np.empty((0, 4)) if extra_gains is None
             else np.atleast_2d(np.asarray(extra_gains, dtype=np.float64)))
    n = genes.shape[0]
    sim_all = objective.resimulate(np.vstack([genes, extra]) if extra.size else genes)
    objective.reference_evaluations -= extra.shape[0]  # counted by whoever uses them
    sim = _rows(sim_all, slice(0, n))
    unranked = _candidates(sim, genes, fast_costs)
    candidates = [unranked[i] for i in np.argsort(sim.cost, kind="stable")]
    extras = (_candidates(_rows(sim_all, slice(n, None)), extra,
                          np.full(extra.shape[0], np.nan)) if extra.size else [])
    settings = {**settings, "pw_variation_weight": objective.pw_variation_weight,
                "members": len(objective.models), "uncertainty_k": objective.uncertainty_k}
    rel = np.abs(fast_costs - sim.cost) / np.maximum(np.abs(sim.cost), 1e-12)
    return TuningResult(
        optimizer=optimizer, reference=objective.reference, condition=objective.condition,
        seed=seed, candidates=candidates, evaluations=objective.evaluations,
        reference_evaluations=objective.reference_evaluations,
        elapsed_s=time.perf_counter() - start, t_s=sim.t_s, ref_deg=sim.ref_deg, box=box,
        settings=settings, fast_cost_max_rel_diff=float(np.max(rel)), extra=extras,
    )


def _rows(sim: EnsembleSimulation, rows: slice) -> EnsembleSimulation:
    """The simulation of some rows (gain sets) of ``sim``."""
    results = [replace(r, angle_deg=r.angle_deg[rows], pw_us=r.pw_us[rows],
                       gains=r.gains[rows]) for r in sim.results]
    costs = [TuningCost(cost=c.cost[rows], breakdown=_breakdown_rows(c.breakdown, rows),
                        pw_variation_per_s=c.pw_variation_per_s[rows]) for c in sim.costs]
    return EnsembleSimulation(results, costs, sim.uncertainty_k)


def _breakdown_rows(b: CostBreakdown, rows: slice) -> CostBreakdown:
    return replace(b, **{f.name: getattr(b, f.name)[rows] for f in fields(b)
                         if isinstance(getattr(b, f.name), np.ndarray)})


INCUMBENT_SOURCE = "incumbent"
"""``source`` of the candidate that is the patient's best safe run (:func:`keep_incumbent`)."""


def simulated_candidates(result: TuningResult, model: NarxMlp | Sequence[NarxMlp],
                         gains: npt.ArrayLike, *, pw0_us: float, pw_upper_us: float,
                         duration_s: float | None = None, source: str = "") -> list[Candidate]:
    """Gain sets (B, 4) the tuner did not find, as candidates of ``result``: simulated in one
    pass on the models' reference path with the tuning's own cost settings (box, PW-variation
    weight, k), so their costs, RMSE and spread compare with the tuner's candidates;
    ``source`` marks them. One pass costs about as much for B gain sets as for one."""
    genes = np.atleast_2d(np.asarray(gains, dtype=np.float64))
    sim = simulate_gains(model, genes, result.reference, result.condition, pw0_us=pw0_us,
                         pw_upper_us=pw_upper_us, duration_s=duration_s, box=result.box,
                         pw_variation_weight=float(result.settings.get(
                             "pw_variation_weight", PW_VARIATION_WEIGHT_DEG)),
                         uncertainty_k=float(result.settings.get(
                             "uncertainty_k", UNCERTAINTY_K)))
    return [replace(c, source=source) for c in _candidates(sim, genes, sim.cost)]


def simulated_candidate(result: TuningResult, model: NarxMlp | Sequence[NarxMlp],
                        gains: Sequence[float], *, pw0_us: float, pw_upper_us: float,
                        duration_s: float | None = None, source: str = "") -> Candidate:
    """One gain set as a candidate of ``result`` (:func:`simulated_candidates`)."""
    return simulated_candidates(result, model, [gains], pw0_us=pw0_us,
                                pw_upper_us=pw_upper_us, duration_s=duration_s,
                                source=source)[0]


def keep_incumbent(result: TuningResult, model: NarxMlp | Sequence[NarxMlp],
                   incumbent_gains: Sequence[float], recorded_rmse_deg: float, *,
                   pw0_us: float, pw_upper_us: float, duration_s: float | None = None,
                   ) -> TuningResult:
    """The patient's best safe gains first, unless the models predict a clear gain over them.

    The models rank gain sets poorly on a patient they were not designed on (docs/tuning.md),
    so a gain set that already ran well on the patient (the incumbent: the best safe run, the
    trust region's centre) is what the tuner must beat. The incumbent is simulated on the
    models like the candidates; the tuner's best replaces it only when its simulated RMSE is
    lower by more than the models' own error on the incumbent (|simulated - recorded| RMSE,
    measured on this patient; a best within :data:`CANDIDATE_SEPARATION` of the incumbent is
    the incumbent). Otherwise the incumbent becomes the first candidate. Either way the
    others follow by cost (those that are choices of their own), the incumbent stays on the
    list and the list keeps its length. ``result.settings["incumbent"]`` says what was
    compared and which won.
    """
    genes = np.asarray([incumbent_gains], dtype=np.float64)
    inc = simulated_candidate(result, model, genes[0], pw0_us=pw0_us, pw_upper_us=pw_upper_us,
                              duration_s=duration_s, source=INCUMBENT_SOURCE)
    best = result.best
    margin_deg = abs(inc.rmse_deg - float(recorded_rmse_deg))
    others = [c for c in result.candidates if is_separate(c.gains.as_tuple(), genes)]
    tuner_wins = bool(others and others[0] is best and best.tracks
                      and best.rmse_deg + margin_deg < inc.rmse_deg)
    n = len(result.candidates)  # the incumbent always stays on the list, the worst goes
    ranked = ([best, *sorted([inc, *others[1:n - 1]], key=lambda c: c.cost)] if tuner_wins
              else [inc, *others[:n - 1]])
    note = {"gains": dict(zip(GAIN_NAMES, map(float, genes[0]), strict=True)),
            "recorded_rmse_deg": float(recorded_rmse_deg), "model_rmse_deg": inc.rmse_deg,
            "tuner_best_model_rmse_deg": best.rmse_deg, "margin_deg": margin_deg,
            "kept": not tuner_wins}
    return replace(result, candidates=ranked,
                   reference_evaluations=result.reference_evaluations + 1,
                   settings={**result.settings, "incumbent": note})


# --- baselines on the same budget ------------------------------------------------------------

def _budget(budget: int | None, n_candidates: int | None,
            preset: str | IgaSettings) -> tuple[int, int]:
    """(evaluations, candidates kept) of a baseline: by default those of the IGA's ``preset``
    (its evaluation count and its Ng), so that the comparison is on the same budget."""
    settings = preset_settings(preset)
    n = settings.evaluation_budget if budget is None else int(budget)
    if n < 1:
        raise ValueError(f"the evaluation budget must be >= 1, got {n}")
    return n, settings.generations if n_candidates is None else n_candidates


def tune_cmaes(
    model: NarxMlp | Sequence[NarxMlp], reference: Reference | str,
    condition: Condition | str = Condition.HEALTHY,
    *, pw0_us: float, pw_upper_us: float, budget: int | None = None,
    preset: str | IgaSettings = "first-session", seed: int = 0,
    progress: ProgressCallback | None = None, box: GainBox = DEFAULT_BOX,
    ts_s: float = DEFAULT_TS_S, tau_s: float = DEFAULT_TAU_S, duration_s: float | None = None,
    n_candidates: int | None = None, pw_variation_weight: float = PW_VARIATION_WEIGHT_DEG,
    uncertainty_k: float = UNCERTAINTY_K,
) -> TuningResult:
    """Tune with CMA-ES (``cmaes`` package) on the same box, objective and budget as the IGA.

    CMA-ES searches the box scaled to [0, 1]^4 (the gains' ranges differ by a factor of 15),
    starting at its centre with sigma 0.25 and its default population size. ``budget`` defaults
    to the IGA's evaluation count for ``preset``; the best ``n_candidates`` (default: the
    preset's Ng) distinct gain sets are returned, re-simulated on the reference path.
    """
    from cmaes import CMA

    n_eval, keep = _budget(budget, n_candidates, preset)
    start = time.perf_counter()
    objective = Objective(model, reference, condition, pw0_us=pw0_us, pw_upper_us=pw_upper_us,
                          ts_s=ts_s, tau_s=tau_s, duration_s=duration_s,
                          pw_variation_weight=pw_variation_weight, box=box,
                          uncertainty_k=uncertainty_k)
    opt = CMA(mean=np.full(4, 0.5), sigma=0.25, bounds=np.tile([0.0, 1.0], (4, 1)), seed=seed)
    gens = _Generations(progress)
    seen_g, seen_c = [], []
    while objective.evaluations < n_eval:
        n = min(opt.population_size, n_eval - objective.evaluations)
        xs = np.array([opt.ask() for _ in range(n)])
        genes = box.reflect(box.lo + xs * box.width)
        costs = objective(genes)
        seen_g.append(genes)
        seen_c.append(costs)
        if n == opt.population_size:
            opt.tell(list(zip(xs, costs, strict=True)))
        gens.done(float(np.min(np.concatenate(seen_c))))
    genes, costs = unique_rows(np.vstack(seen_g), np.concatenate(seen_c), box)
    meta = {"budget": n_eval, "population": opt.population_size, "sigma0": 0.25}
    return _finalise("cmaes", objective, genes[:keep], costs[:keep], seed, box, meta, start)


def tune_random(
    model: NarxMlp | Sequence[NarxMlp], reference: Reference | str,
    condition: Condition | str = Condition.HEALTHY,
    *, pw0_us: float, pw_upper_us: float, budget: int | None = None,
    preset: str | IgaSettings = "first-session", seed: int = 0, box: GainBox = DEFAULT_BOX,
    ts_s: float = DEFAULT_TS_S, tau_s: float = DEFAULT_TAU_S, duration_s: float | None = None,
    n_candidates: int | None = None, pw_variation_weight: float = PW_VARIATION_WEIGHT_DEG,
    uncertainty_k: float = UNCERTAINTY_K,
) -> TuningResult:
    """Baseline: ``budget`` gain sets drawn uniformly in the box, the best returned."""
    n_eval, keep = _budget(budget, n_candidates, preset)
    start = time.perf_counter()
    objective = Objective(model, reference, condition, pw0_us=pw0_us, pw_upper_us=pw_upper_us,
                          ts_s=ts_s, tau_s=tau_s, duration_s=duration_s,
                          pw_variation_weight=pw_variation_weight, box=box,
                          uncertainty_k=uncertainty_k)
    genes = box.sample(np.random.default_rng(seed), n_eval)
    genes, costs = unique_rows(genes, objective(genes), box)
    return _finalise("random", objective, genes[:keep], costs[:keep], seed, box,
                     {"budget": n_eval}, start)


OPTIMIZERS: dict[str, Callable[..., TuningResult]] = {
    "iga": tune_iga, "cmaes": tune_cmaes, "random": tune_random,
}
