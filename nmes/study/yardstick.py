"""The study's yardstick (issue 25): paired statistics, twin runs' metrics, the population set
and the plant-side ceiling search.

Every comparison of the headline is paired: the tuned run and the run it is compared with
start from the same plant state (a ``copy.deepcopy`` of the plant just before the real tuned
run, same noise draws), so the per-session log-ratio log(tuned RMSE / other RMSE) carries no
between-session or order effect. The headline is the geometric mean of those ratios
(exp of the mean log-ratio) with a seeded percentile-bootstrap 95 % interval. A run that never
tracked (NC) is not dropped: it counts with its RMSE over the whole run it made.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from nmes.control import RiseController, RiseGains
from nmes.plant import Plant
from nmes.protocols import ControlledRun, execute
from nmes.recordings import Recording
from nmes.tuning import SPEC_BOX, GainBox

FloatArray = npt.NDArray[np.float64]

BOOTSTRAP_RESAMPLES = 4000
"""Resamples of the paired bootstrap (percentile interval)."""

BOOTSTRAP_SEED = 25
"""Seed of the headline's bootstraps: the same study.json gives the same intervals."""

STEP_SETTLED_AFTER_S = 5.0
"""The step's RMSE is also reported from this time on (after its rise)."""

CEILING_CMAES_RUNS = 300
"""Plant runs of the ceiling's CMA-ES search in SPEC 5's whole box (issue 25: at least 300)."""

CEILING_CMAES_SIGMA = 0.25
"""CMA-ES's initial step in the box scaled to [0, 1]^4 (as :func:`nmes.tuning.tune_cmaes`)."""

POPULATION_SET: dict[str, RiseGains] = {
    "sine": RiseGains(5.0, 2.0, 15.0, 3.0),
    "step": RiseGains(5.0, 2.0, 15.0, 3.0),
}
"""Baseline (c): one fixed gain set per reference for every patient, chosen on the design
cohorts only (:data:`nmes.study.cohort.DESIGN_SEEDS`) by :func:`choose_population_set`
(``python -m nmes.study.yardstick``): of 32 sets, the paper's set 4 had the lowest geometric
mean RMSE over the 8 design individuals for both references (sine 4.60 deg, step 4.99 deg);
docs/study.md, "The yardstick"."""


# --- metrics of a run ----------------------------------------------------------------------

def reported_rmse_deg(recording: Recording) -> float:
    """RMSE of the whole run (deg), NC or not: what the yardstick counts for every run."""
    return float(np.sqrt(np.mean((recording.angle_deg - recording.ref_deg) ** 2)))


def rmse_after_deg(recording: Recording, after_s: float = STEP_SETTLED_AFTER_S) -> float:
    """RMSE from ``after_s`` into the run to its end (deg); the step's error once risen."""
    t = recording.t_s - recording.t_s[0]
    keep = t >= after_s - 1e-9
    if not keep.any():
        raise ValueError(f"the run ends before {after_s:g} s")
    err = recording.angle_deg[keep] - recording.ref_deg[keep]
    return float(np.sqrt(np.mean(err**2)))


# --- paired statistics ---------------------------------------------------------------------

def paired_log_ratios(tuned: Sequence[float], other: Sequence[float]) -> FloatArray:
    """log(tuned / other) per pair; both sides must be finite and > 0 (RMSE in deg)."""
    a = np.asarray(tuned, dtype=np.float64)
    b = np.asarray(other, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError("paired values must be two 1-D sequences of one length")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(a > 0)
            and np.all(b > 0)):
        raise ValueError("paired RMSEs must be finite and > 0")
    return np.log(a / b)


def bootstrap_mean_ci(values: Sequence[float] | FloatArray, *, seed: int = BOOTSTRAP_SEED,
                      resamples: int = BOOTSTRAP_RESAMPLES,
                      level: float = 0.95) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of ``values`` (resampled with replacement).

    One value gives a zero-width interval at it (there is nothing to resample); an empty
    sequence is refused.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("a bootstrap needs at least one value")
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(int(resamples), x.size))].mean(axis=1)
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [tail, 1.0 - tail])
    return float(lo), float(hi)


def paired_ratio(tuned: Sequence[float], other: Sequence[float], *,
                 seed: int = BOOTSTRAP_SEED) -> dict[str, Any]:
    """The paired comparison: ``ratio`` = exp(mean log(tuned / other)) and ``ci95`` its
    bootstrap 95 % interval as ratios, with ``n`` pairs and ``log_ratio_mean``; ratio None
    without pairs, interval None with fewer than two (one pair says nothing of the spread)."""
    logs = paired_log_ratios(tuned, other)
    if logs.size == 0:
        return {"n": 0, "ratio": None, "ci95": None, "log_ratio_mean": None}
    ci = None
    if logs.size >= 2:
        lo, hi = bootstrap_mean_ci(logs, seed=seed)
        ci = [math.exp(lo), math.exp(hi)]
    return {"n": int(logs.size), "ratio": math.exp(float(logs.mean())), "ci95": ci,
            "log_ratio_mean": float(logs.mean())}


# --- runs on twins of the plant ------------------------------------------------------------

@dataclass(frozen=True)
class TwinSetup:
    """What a controlled run on a twin of the plant needs besides the gains."""

    reference: str
    condition: str
    rho_min_us: float
    pw_upper_us: float
    run_s: float | None = None

    def run(self, state: Plant, gains: Sequence[float] | FloatArray) -> Recording:
        """The gains' controlled run on a fresh ``copy.deepcopy(state)`` (``state`` untouched)."""
        controller = RiseController(*map(float, gains), pw0_us=self.rho_min_us,
                                    pw_upper_us=self.pw_upper_us)
        return execute(ControlledRun(controller, self.reference, self.condition, self.run_s),
                       copy.deepcopy(state))


def plant_cmaes(score: Callable[[FloatArray], float], *, box: GainBox = SPEC_BOX,
                runs: int = CEILING_CMAES_RUNS, seed: int = 0,
                ) -> tuple[FloatArray, FloatArray]:
    """CMA-ES on the plant: ``runs`` evaluations of ``score(gains)`` (one plant run each) in
    ``box``, scaled to [0, 1]^4, from its centre with sigma :data:`CEILING_CMAES_SIGMA`.

    Returns every evaluated gain set (runs, 4) and its score (runs,), in evaluation order.
    The plant protocol runs one sample at a time, so the runs are not batched.
    """
    from cmaes import CMA

    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    opt = CMA(mean=np.full(4, 0.5), sigma=CEILING_CMAES_SIGMA,
              bounds=np.tile([0.0, 1.0], (4, 1)), seed=int(seed))
    genes: list[FloatArray] = []
    scores: list[float] = []
    while len(scores) < runs:
        n = min(opt.population_size, runs - len(scores))
        xs = [opt.ask() for _ in range(n)]
        told = []
        for x in xs:
            g = box.reflect(box.lo + np.clip(x, 0.0, 1.0) * box.width)
            s = float(score(g))
            genes.append(g)
            scores.append(s)
            told.append((x, s))
        if n == opt.population_size:
            opt.tell(told)
    return np.vstack(genes), np.asarray(scores)


@dataclass
class CeilingSearch:
    """The ceiling of one tuned run: the best reported RMSE on twins of the plant in the tuned
    run's state among the tuned gains, the incumbent, every candidate the tuner returned and a
    CMA-ES search in SPEC 5's box.

    ``best_by_source`` holds each source's best RMSE (deg); ``plant_runs`` how many twin runs
    the search made; ``elapsed_s`` its wall time (not part of the results).
    """

    gains: RiseGains
    rmse_deg: float
    source: str
    best_by_source: dict[str, float]
    plant_runs: int
    elapsed_s: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {"gains": dict(zip(("alpha1", "alpha2", "ks", "beta"), self.gains.as_tuple(),
                                  strict=True)),
                "rmse_deg": self.rmse_deg, "source": self.source,
                "best_by_source": self.best_by_source, "plant_runs": self.plant_runs,
                "elapsed_s": self.elapsed_s}


def ceiling_search(setup: TwinSetup, state: Plant, *, tuned: Sequence[float],
                   incumbent: Sequence[float] | None, candidates: Sequence[Sequence[float]],
                   seed: int, cmaes_runs: int = CEILING_CMAES_RUNS) -> CeilingSearch:
    """The ceiling of one tuned run (see :class:`CeilingSearch`); ``state`` is not touched."""
    started = time.perf_counter()
    runs = 0

    def score(g: Sequence[float] | FloatArray) -> float:
        nonlocal runs
        runs += 1
        return reported_rmse_deg(setup.run(state, g))

    pool: list[tuple[str, FloatArray, float]] = [("tuned", np.asarray(tuned, float),
                                                   score(tuned))]
    if incumbent is not None:
        pool.append(("incumbent", np.asarray(incumbent, float), score(incumbent)))
    pool += [("candidate", np.asarray(c, float), score(c)) for c in candidates]
    genes, scores = plant_cmaes(score, runs=cmaes_runs, seed=seed)
    pool += [("cmaes", g, float(s)) for g, s in zip(genes, scores, strict=True)]
    best_by: dict[str, float] = {}
    for source, _g, s in pool:
        best_by[source] = min(best_by.get(source, math.inf), s)
    source, g, s = min(pool, key=lambda p: p[2])
    return CeilingSearch(RiseGains(*map(float, g)), float(s), source, best_by, runs,
                         time.perf_counter() - started)


# --- the population set ----------------------------------------------------------------------

def choose_population_set(seeds: Sequence[int], families: Sequence[str] = ("knee", "hill"),
                          *, random_sets: int = 24, seed: int = 0,
                          ) -> dict[str, dict[str, Any]]:
    """Baseline (c): per reference, the gain set of lowest geometric-mean RMSE over the quick
    cohort's individuals (H1 healthy, P1 SCI) of the design ``seeds`` and ``families``.

    Candidates: the paper's five empirical sets, the closed-loop identification segments'
    gains, SPEC 5's box centre and ``random_sets`` sets drawn in SPEC 5's box (seeded). Each
    runs on a copy of each individual after its rho tests (first-session state, PW0 = rho_min,
    the session's upper bound). Returns per reference the chosen gains and the scores.
    """
    from nmes.plant_families import build_plant
    from nmes.protocols import CLOSED_LOOP_SEGMENTS, run_rho_tests, session_pw_upper_us
    from nmes.study.cohort import EMPIRICAL_GAINS, cohort

    sets = [g.as_tuple() for g in EMPIRICAL_GAINS]
    sets += [g.as_tuple() for _ref, g in CLOSED_LOOP_SEGMENTS]
    sets.append(tuple(SPEC_BOX.lo + SPEC_BOX.width / 2))
    sets += [tuple(g) for g in SPEC_BOX.sample(np.random.default_rng(seed), random_sets)]
    unique = list(dict.fromkeys(tuple(round(float(v), 4) for v in s) for s in sets))
    plants = []
    for family in families:
        for s in seeds:
            for spec in cohort(int(s), quick=True):
                plant = build_plant(family, spec.condition, spec.seed)
                rho, _recs = run_rho_tests(plant, spec.condition)
                plant.rest(180.0)
                plants.append((plant, spec.condition, rho.rho_min_us,
                               session_pw_upper_us(rho.rho_max_us)))
    out: dict[str, dict[str, Any]] = {}
    for ref in ("sine", "step"):
        logs = np.zeros(len(unique))
        for plant, condition, pw0, upper in plants:
            setup = TwinSetup(ref, condition, pw0, upper)
            logs += np.log([reported_rmse_deg(setup.run(plant, g)) for g in unique])
        geo = np.exp(logs / len(plants))
        best = int(np.argmin(geo))
        out[ref] = {"gains": unique[best], "geometric_mean_rmse_deg": float(geo[best]),
                    "candidates": [{"gains": g, "geometric_mean_rmse_deg": float(v)}
                                   for g, v in zip(unique, geo, strict=True)],
                    "plants": len(plants)}
    return out


if __name__ == "__main__":  # python -m nmes.study.yardstick: the population set's choice
    import json

    from nmes.study.cohort import DESIGN_SEEDS

    choice = choose_population_set(DESIGN_SEEDS)
    for ref, d in choice.items():
        print(ref, json.dumps(d["gains"]), f"{d['geometric_mean_rmse_deg']:.3f} deg over "
              f"{d['plants']} plants")
