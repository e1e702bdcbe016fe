"""The study's yardstick (issue 25): paired statistics, exact counterbalance, baselines and
the plant-side ceiling search."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from nmes.bayes import RunObservation
from nmes.plant import VirtualKnee
from nmes.recordings import Recording
from nmes.study import cohort
from nmes.study.cohort import DESIGN_SEEDS, EVALUATION_SEEDS
from nmes.study.session import best_empirical_so_far, run_order
from nmes.study.tables import HEADLINE_KEYS, headline_value
from nmes.study.yardstick import (
    POPULATION_SET,
    TwinSetup,
    bootstrap_mean_ci,
    ceiling_search,
    paired_log_ratios,
    paired_ratio,
    plant_cmaes,
    reported_rmse_deg,
    rmse_after_deg,
)
from nmes.tuning import SPEC_BOX


def test_paired_ratio_recovers_a_known_ratio_with_an_interval_that_covers_it() -> None:
    rng = np.random.default_rng(3)
    other = rng.uniform(4.0, 9.0, 40)
    tuned = other * 0.7 * np.exp(rng.normal(0.0, 0.2, 40))  # true geometric ratio 0.7
    p = paired_ratio(tuned, other)
    assert p["n"] == 40
    assert p["ratio"] == pytest.approx(math.exp(np.mean(np.log(tuned / other))))
    assert abs(p["ratio"] - 0.7) < 0.07
    lo, hi = p["ci95"]
    assert lo < p["ratio"] < hi and lo < 0.7 < hi
    # about 2 standard errors each side: 0.2 / sqrt(40) in log units
    assert math.log(hi / lo) == pytest.approx(2 * 1.96 * 0.2 / math.sqrt(40), rel=0.35)
    assert paired_ratio(tuned, other) == p  # seeded: the same study gives the same interval
    # pairing matters: the ratio of means of the same numbers is not the paired ratio
    assert paired_ratio(tuned[:10], other[:10])["ci95"] != p["ci95"]


def test_a_constant_ratio_has_a_zero_width_interval_and_one_pair_none() -> None:
    p = paired_ratio([2.0, 3.0, 4.0], [4.0, 6.0, 8.0])
    assert p["ratio"] == pytest.approx(0.5)
    assert p["ci95"] == pytest.approx([0.5, 0.5])
    one = paired_ratio([2.0], [4.0])
    assert one["ratio"] == pytest.approx(0.5) and one["ci95"] is None
    assert paired_ratio([], [])["ratio"] is None


def test_bootstrap_interval_covers_the_mean_about_95_percent_of_the_time() -> None:
    rng = np.random.default_rng(11)
    hits = 0
    trials = 200
    for i in range(trials):
        x = rng.normal(0.3, 1.0, 30)
        lo, hi = bootstrap_mean_ci(x, seed=i, resamples=1000)
        hits += lo <= 0.3 <= hi
    assert 0.88 <= hits / trials <= 0.99


def test_paired_statistics_refuse_bad_input() -> None:
    with pytest.raises(ValueError, match="one length"):
        paired_log_ratios([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="finite and > 0"):
        paired_log_ratios([1.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="finite and > 0"):
        paired_log_ratios([1.0, float("nan")], [1.0, 1.0])
    with pytest.raises(ValueError, match="at least one"):
        bootstrap_mean_ci([])


def test_nc_run_keeps_its_whole_run_rmse_and_the_step_is_measured_after_5_s() -> None:
    t = np.arange(0, 10, 0.005)
    ref = np.full(t.size, 40.0)
    angle = np.where(t < 5.0, 0.0, 38.0)  # 40 deg off for 5 s, then 2 deg off
    rec = Recording(t, ref, angle, np.zeros(t.size), name="x")
    assert reported_rmse_deg(rec) == pytest.approx(math.sqrt((1600 + 4) / 2), rel=1e-3)
    assert rmse_after_deg(rec) == pytest.approx(2.0)
    never = Recording(t, ref, np.zeros(t.size), np.zeros(t.size), name="nc")
    assert reported_rmse_deg(never) == pytest.approx(40.0)  # NC, yet counted


@pytest.mark.parametrize("seeds", [DESIGN_SEEDS, EVALUATION_SEEDS])
def test_run_order_is_exactly_counterbalanced_over_a_pooled_cohort(
        seeds: tuple[int, ...]) -> None:
    for quick in (True, False):
        first = {"sine": [], "step": []}
        for study_seed in seeds:
            for spec in cohort(study_seed, quick=quick):
                for k in range(spec.sessions):
                    order = run_order(k, spec.seed)
                    first["sine"].append(order[0][1])
                    first["step"].append(order[2][1])
                    assert sorted(order) == sorted(run_order(k))  # the same four runs
        for ref, leads in first.items():
            assert leads.count("tuned") == leads.count("empirical"), (ref, quick)
    assert set(DESIGN_SEEDS).isdisjoint(EVALUATION_SEEDS)


def test_best_empirical_so_far_is_the_lowest_rmse_empirical_run() -> None:
    def obs(gains: tuple[float, float, float, float], rmse: float, gain_set: str,
            ) -> RunObservation:
        return RunObservation(gains, 0, rmse, 0.9, 0.0, "", gain_set)

    past = [obs((1, 2, 30, 5), 6.0, "empirical"), obs((3, 3, 40, 3), 2.0, "tuned"),
            obs((0.5, 1, 30, 1.5), 4.0, "empirical"), obs((5, 2, 15, 3), 9.0, "empirical")]
    assert best_empirical_so_far(past).as_tuple() == (0.5, 1, 30, 1.5)
    assert best_empirical_so_far(past[1:2]) is None
    assert set(POPULATION_SET) == {"sine", "step"}


def test_plant_cmaes_stays_in_the_box_and_spends_its_budget() -> None:
    target = SPEC_BOX.lo + 0.3 * SPEC_BOX.width
    genes, scores = plant_cmaes(lambda g: float(np.sum(((g - target) / SPEC_BOX.width) ** 2)),
                                runs=120, seed=2)
    assert genes.shape == (120, 4) and scores.shape == (120,)
    assert np.all(SPEC_BOX.contains(genes))
    assert scores.min() < 0.01  # it searches, not samples: the optimum is found


@pytest.mark.slow  # 12 plant runs of 10 s
def test_ceiling_is_at_least_as_good_as_every_set_it_ran_and_leaves_the_plant_alone() -> None:
    knee = VirtualKnee.from_preset("healthy", 5)
    knee.rest(30.0)
    before = copy.deepcopy(knee)
    setup = TwinSetup("sine", "healthy", 150.0, 300.0, run_s=10.0)
    tuned = (1.0, 2.0, 30.0, 5.0)
    search = ceiling_search(setup, knee, tuned=tuned, incumbent=(0.8, 1.2, 20.5, 2.5),
                            candidates=[(2.0, 3.0, 40.0, 4.0)], seed=0, cmaes_runs=9)
    assert search.plant_runs == 12
    assert set(search.best_by_source) == {"tuned", "incumbent", "candidate", "cmaes"}
    assert search.rmse_deg == min(search.best_by_source.values())
    # twins are exact: the tuned gains on a twin give what the search saw
    assert reported_rmse_deg(setup.run(knee, tuned)) == search.best_by_source["tuned"]
    assert knee.time_s == before.time_s and knee.read_angle_deg() == before.read_angle_deg()


def test_headline_keys_are_dotted_paths() -> None:
    d = {"paired": {"ratio": 0.8, "ci95": [0.7, 0.9]}}
    assert headline_value(d, "paired.ci95") == [0.7, 0.9]
    with pytest.raises(KeyError):
        headline_value(d, "nc.tuned")
    assert len(HEADLINE_KEYS) == len(set(HEADLINE_KEYS)) == 13
