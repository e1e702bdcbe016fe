"""The IGA (SPEC 5): operators, stages, presets, penalties, determinism, and that it optimises."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nmes.narx import NarxMlp
from nmes.simulation import (
    NON_TRACKING_COST,
    UNSTABLE_COST,
    result_cost,
    simulate_closed_loop,
    transient_s_of,
)
from nmes.trust import tuning_box
from nmes.tuning import (
    DEFAULT_BOX,
    NON_TRACKING_CENTRE_WEIGHT_DEG,
    PAPER_GAIN_WIDTH,
    PRESETS,
    PW_VARIATION_WEIGHT_DEG,
    SPEC_BOX,
    GainBox,
    IgaSettings,
    accept_children,
    centre_distance,
    complete_ga,
    crossover,
    distinct_finalists,
    fast_ga,
    gain_separation,
    is_duplicate,
    is_separate,
    keep_incumbent,
    mutate,
    pw_variation_per_s,
    real_initial_population,
    replace_two_worst,
    run_iga,
    trust_region,
    tune_cmaes,
    tune_iga,
    tune_random,
    tuning_cost,
)
from nmes_cli.main import main
from tests.unit.test_simulation import first_order_model

PW = {"pw0_us": 120.0, "pw_upper_us": 300.0}


def sphere(box: GainBox,
           centre: np.ndarray) -> tuple[list[int], Callable[[np.ndarray], np.ndarray]]:
    """A cheap objective on the box (squared distance to ``centre`` in box units), counted."""
    calls = [0]

    def evaluate(genes: np.ndarray) -> np.ndarray:
        g = np.atleast_2d(genes)
        calls[0] += g.shape[0]
        return np.asarray(np.sum(((g - centre) / box.width) ** 2, axis=1))
    return calls, evaluate


@pytest.fixture(scope="module")
def model() -> NarxMlp:
    return first_order_model()


@pytest.mark.slow  # an IGA tuning on a model
def test_candidates_say_whether_they_reach_the_reference(model: NarxMlp) -> None:
    reachable = tune_iga(model, "step", seed=1, **PW)
    # a bound just above rho_min leaves the 30 deg step out of the model's reach
    capped = tune_iga(model, "step", seed=1, pw0_us=120.0, pw_upper_us=121.0)
    assert reachable.candidates[0].tracks and reachable.to_dict()["candidates"][0]["tracks"]
    assert not any(c.tracks for c in capped.candidates)
    assert not any(c["tracks"] for c in capped.to_dict()["candidates"])


def test_presets_match_the_paper() -> None:
    first, later = PRESETS["first-session"], PRESETS["later-session"]
    assert (first.population, first.mutation_rate, first.generations, first.restarts) == \
        (8, 0.5, 6, 1)
    assert (later.population, later.mutation_rate, later.generations, later.restarts) == \
        (10, 0.3, 30, 1)


def test_default_box_is_the_documented_one() -> None:
    assert SPEC_BOX.lower == (0.5, 1.0, 15.0, 1.0)
    assert SPEC_BOX.upper == (5.0, 7.0, 80.0, 8.0)
    # docs/tuning.md: SPEC's lower bounds, the top of SPEC's box cut off
    assert DEFAULT_BOX.lower == SPEC_BOX.lower
    assert DEFAULT_BOX.upper == (4.0, 5.0, 40.0, 8.0)
    with pytest.raises(ValueError, match="lower < upper"):
        GainBox(lower=(1.0, 1.0, 1.0, 1.0), upper=(0.5, 2.0, 2.0, 2.0))


def test_crossover_is_in_the_middle() -> None:
    p1, p2 = np.array([1.0, 2.0, 3.0, 4.0]), np.array([10.0, 20.0, 30.0, 40.0])
    c1, c2 = crossover(p1, p2)
    np.testing.assert_array_equal(c1, [1.0, 2.0, 30.0, 40.0])
    np.testing.assert_array_equal(c2, [10.0, 20.0, 3.0, 4.0])


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rate=st.floats(0.0, 1.0),
       u=st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4))
def test_mutation_stays_in_the_box_and_moves_at_most_one_gene(seed: int, rate: float,
                                                               u: list[float]) -> None:
    box = DEFAULT_BOX
    genes = box.lo + np.array(u) * box.width
    out = mutate(genes, box, rate, np.random.default_rng(seed), 0.05, 1.0)
    assert box.contains(out)[0]
    assert np.count_nonzero(out != genes) <= 1
    assert np.all(np.abs(out - genes) <= box.width)


def test_mutation_rate_zero_and_one() -> None:
    rng = np.random.default_rng(3)
    genes = DEFAULT_BOX.lo + 0.5 * DEFAULT_BOX.width
    assert all(np.array_equal(mutate(genes, DEFAULT_BOX, 0.0, rng), genes) for _ in range(50))
    changed = [np.count_nonzero(mutate(genes, DEFAULT_BOX, 1.0, rng) != genes)
               for _ in range(200)]
    assert set(changed) == {1}


def test_mutation_reflects_at_the_lower_bound() -> None:
    box = DEFAULT_BOX
    # absolute value then reflection: alpha1 at the bound pushed below comes back above it
    rng = np.random.default_rng(0)
    outs = np.array([mutate(box.lo.copy(), box, 1.0, rng, 0.2, 0.2) for _ in range(300)])
    assert np.all(outs >= box.lo) and np.any(outs > box.lo)


def test_fast_ga_replaces_the_two_worst() -> None:
    pop = np.arange(20, dtype=float).reshape(5, 4) + 1
    costs = np.array([3.0, 9.0, 1.0, 7.0, 5.0])
    children = np.array([[0.1] * 4, [0.2] * 4])
    new_pop, new_costs = replace_two_worst(pop, costs, children, np.array([8.0, 20.0]))
    # rows 1 (cost 9) and 3 (cost 7) were the worst: replaced even by worse children
    assert sorted(new_costs.tolist()) == [1.0, 3.0, 5.0, 8.0, 20.0]
    np.testing.assert_array_equal(new_pop[[0, 2, 4]], pop[[0, 2, 4]])
    assert {tuple(r) for r in new_pop[[1, 3]]} == {tuple(r) for r in children}


def test_complete_ga_rejects_duplicates_and_non_improving_children() -> None:
    box = DEFAULT_BOX
    pop = box.lo + np.array([[0.1] * 4, [0.5] * 4, [0.9] * 4]) * box.width
    costs = np.array([1.0, 2.0, 3.0])
    near_copy = pop[0] + 1e-4 * box.width
    worse = box.lo + 0.3 * box.width
    new_pop, new_costs, n = accept_children(pop, costs, np.stack([near_copy, worse]),
                                            np.array([0.5, 3.5]), box)
    assert n == 0
    np.testing.assert_array_equal(new_pop, pop)
    better = box.lo + 0.3 * box.width
    new_pop, new_costs, n = accept_children(pop, costs, better[None], np.array([2.5]), box)
    assert n == 1
    np.testing.assert_array_equal(new_pop[2], better)  # took the worst's place
    assert new_costs.tolist() == [1.0, 2.0, 2.5]


def test_rip_gets_the_best_of_each_generation() -> None:
    box = DEFAULT_BOX
    _calls, evaluate = sphere(box, box.lo + 0.3 * box.width)
    reported: list[tuple[int, float]] = []
    s = IgaSettings(population=8, mutation_rate=0.5, generations=12)
    rip_g, rip_c, _fin_g, fin_c = fast_ga(evaluate, box, s, np.random.default_rng(1),
                                         None)
    assert rip_g.shape == (12, 4)
    np.testing.assert_allclose(evaluate(rip_g), rip_c)
    # the best of the last generation is the best of the final population
    assert rip_c[-1] == fin_c.min()
    # the best is never among the 2 worst of 8, so the RIP's costs never get worse
    assert np.all(np.diff(rip_c) <= 0)
    # the same through the progress callback of the whole IGA
    run_iga(evaluate, box, s, np.random.default_rng(1), lambda g, c: reported.append((g, c)))
    assert [g for g, _ in reported] == list(range(1, 25))
    np.testing.assert_allclose([c for _, c in reported[:12]], rip_c)


def test_real_initial_population_is_unique_and_topped_up() -> None:
    box = DEFAULT_BOX
    a, b = box.lo + 0.2 * box.width, box.lo + 0.6 * box.width
    rip_g, rip_c = np.stack([a, a, a, b]), np.array([1.0, 1.0, 1.0, 2.0])
    fin_g = np.stack([a, box.lo + 0.7 * box.width, box.lo + 0.9 * box.width])
    fin_c = np.array([1.0, 4.0, 3.0])
    genes, costs = real_initial_population(rip_g, rip_c, fin_g, fin_c, box, size=3)
    assert costs.tolist() == [1.0, 2.0, 3.0]
    assert not any(is_duplicate(genes[i], np.delete(genes, i, axis=0), box) for i in range(3))


def _pairwise_separate(genes: np.ndarray) -> bool:
    return all(is_separate(genes[i], np.delete(genes, i, axis=0)) for i in range(len(genes)))


def test_distinct_finalists_skip_near_copies_of_the_best() -> None:
    box = DEFAULT_BOX
    best = np.array([2.0, 3.0, 30.0, 3.0])
    # the GA converged: five finalists within 1 % of the paper's ranges of the best
    fin_g = best + np.outer(0.002 * np.arange(6), PAPER_GAIN_WIDTH)
    fin_c = np.linspace(1.0, 1.5, 6)
    ev_g = best + np.array([[0.5, 0, 0, 0], [0.05, 0, 0, 0], [0, 1, 0, 0], [0, 0, 5, 0],
                            [0, 0, 0, 1]])
    ev_c = np.array([3.0, 1.1, 4.0, 5.0, 6.0])
    genes, costs = distinct_finalists((fin_g, fin_c), (ev_g, ev_c), 4, box)
    np.testing.assert_array_equal(genes[0], best)  # the best is always the first
    assert costs.tolist() == [1.0, 3.0, 4.0, 5.0]  # near-copies (1.1-1.5) were skipped
    assert _pairwise_separate(genes)
    assert gain_separation(genes[0], genes[1:]).min() >= 0.03


def test_distinct_finalists_fill_a_tiny_box_with_non_duplicates() -> None:
    box = trust_region([(2.0, 3.0, 30.0, 3.0)], radius=0.001)
    g = box.lo + np.outer(np.linspace(0, 1, 5), box.width)  # all within 0.1 % of a gain range
    genes, costs = distinct_finalists((g, np.arange(5.0)), (g[:0], np.empty(0)), 4, box)
    assert costs.tolist() == [0.0, 1.0, 2.0, 3.0]
    assert not any(is_duplicate(genes[i], np.delete(genes, i, axis=0), box) for i in range(4))


@pytest.mark.parametrize("preset", ["first-session", "later-session"])
def test_iga_candidates_are_choices_of_their_own_in_a_trust_region(preset: str) -> None:
    box = trust_region([(2.0, 3.0, 30.0, 3.0)])
    s = PRESETS[preset]
    for seed in range(5):
        _calls, evaluate = sphere(box, box.lo + 0.4 * box.width)
        genes, costs = run_iga(evaluate, box, s, np.random.default_rng(seed))
        assert len(genes) == s.generations and np.all(np.diff(costs) >= 0)
        # what the tuning page shows: the best, then each next one that is a choice of its own
        shown = [genes[0]]
        for g in genes[1:]:
            if is_separate(g, shown):
                shown.append(g)
        assert len(shown) >= min(s.generations, 5), seed


def test_complete_ga_never_worsens_the_population() -> None:
    box = DEFAULT_BOX
    _calls, evaluate = sphere(box, box.lo + 0.5 * box.width)
    pop = box.sample(np.random.default_rng(0), 6)
    costs = evaluate(pop)
    s = IgaSettings(population=6, mutation_rate=0.5, generations=6, complete_generations=40)
    new_pop, new_costs = complete_ga(evaluate, pop, costs, box, s, np.random.default_rng(0))
    assert np.sort(new_costs)[-1] <= np.sort(costs)[-1]
    assert new_costs.min() <= costs.min()
    assert box.contains(new_pop).all()


def test_iga_beats_random_sampling_on_the_same_budget_cheap_objective() -> None:
    box = DEFAULT_BOX
    s = PRESETS["later-session"]
    iga_best, rnd_best = [], []
    for seed in range(20):
        centre = box.sample(np.random.default_rng(100 + seed), 1)[0]
        calls, evaluate = sphere(box, centre)
        _genes, costs = run_iga(evaluate, box, s, np.random.default_rng(seed))
        assert calls[0] == s.evaluation_budget
        rnd = evaluate(box.sample(np.random.default_rng(seed), s.evaluation_budget))
        iga_best.append(costs[0])
        rnd_best.append(rnd.min())
    assert np.median(iga_best) < np.median(rnd_best)


# IGA and random search on a model, same budget; the cheap-objective twin stays fast
@pytest.mark.slow
def test_iga_beats_random_sampling_on_a_model(model: NarxMlp) -> None:
    # later-session budget (130 runs), step reference: where the GA has room to work; with the
    # first-session budget (32 runs) the IGA and random sampling are about even on this model.
    # SPEC's box and J alone: the optimiser's test (in the narrower default box with the PW
    # term, the two are about even on this model too; docs/tuning.md)
    iga, rnd = [], []
    for seed in range(4):
        kw = {"preset": "later-session", "seed": seed, "duration_s": 20.0, "box": SPEC_BOX,
              "pw_variation_weight": 0.0, **PW}
        iga.append(tune_iga(model, "step", **kw).best.cost)
        rnd.append(tune_random(model, "step", **kw).best.cost)
    print(f"best cost, IGA {np.round(iga, 3)} vs random {np.round(rnd, 3)}")
    assert np.mean(iga) < np.mean(rnd)


def test_tune_iga_result(model: NarxMlp) -> None:
    res = tune_iga(model, "step", seed=4, duration_s=15.0, **PW)
    s = PRESETS["first-session"]
    assert res.evaluations == s.evaluation_budget == 8 + 12 + 12
    assert len(res.candidates) == s.generations
    assert res.reference_evaluations == len(res.candidates)
    costs = [c.cost for c in res.candidates]
    assert costs == sorted(costs)
    assert all(DEFAULT_BOX.contains(list(c.gains.as_tuple()))[0] for c in res.candidates)
    # costs shown are the reference path's, within the stated tolerance of the fast path's
    assert res.fast_cost_max_rel_diff <= 0.01
    best = res.best
    assert best.angle_deg.shape == best.pw_us.shape == best.t_s.shape == (3000,)
    text = json.dumps(res.to_dict(trajectories=True))
    back = json.loads(text)
    assert back["candidates"][0]["gains"]["ks"] == best.gains.ks
    assert len(back["candidates"][0]["angle_deg"]) == 3000
    assert "angle_deg" not in res.to_dict()["candidates"][0]


def test_the_patients_best_run_stays_first_unless_the_models_predict_a_clear_gain(
        model: NarxMlp) -> None:
    kw = {"duration_s": 10.0, **PW}
    res = tune_iga(model, "sine", seed=3, preset=IgaSettings(
        population=6, mutation_rate=0.3, generations=6, complete_generations=2), **kw)
    gains = (0.8, 1.2, 20.5, 2.5)  # a modest set the tuner's best beats on this model
    sim_rmse = keep_incumbent(res, model, gains, 0.0, **kw).settings["incumbent"][
        "model_rmse_deg"]
    assert res.best.rmse_deg < sim_rmse - 0.5
    # recorded as simulated: the models were right on it, so a clear predicted gain wins
    won = keep_incumbent(res, model, gains, sim_rmse, **kw)
    assert won.best is res.best and not won.settings["incumbent"]["kept"]
    assert [c.gains.as_tuple() for c in won.candidates].count(gains) == 1
    # the run came out worse than simulated by more than the predicted gain: the models'
    # error there exceeds the gain, so the gains that ran stay first
    error_deg = sim_rmse - res.best.rmse_deg + 1.0
    kept = keep_incumbent(res, model, gains, sim_rmse + error_deg, **kw)
    note = kept.settings["incumbent"]
    assert note["kept"] and note["margin_deg"] == pytest.approx(error_deg)
    assert kept.best.gains.as_tuple() == gains
    assert len(kept.candidates) == len(res.candidates)
    assert all(is_separate(c.gains.as_tuple(), [gains]) for c in kept.candidates[1:])
    costs = [c.cost for c in kept.candidates[1:]]
    assert costs == sorted(costs)
    # the tuner's best is the incumbent itself (within the separation): it stays first
    same = keep_incumbent(res, model, res.best.gains.as_tuple(), 0.0, **kw)
    assert same.settings["incumbent"]["kept"]
    assert same.best.gains == res.best.gains and len(same.candidates) == len(res.candidates)


@pytest.mark.slow
def test_same_seed_same_result(model: NarxMlp) -> None:
    a = tune_iga(model, "sine", seed=7, duration_s=10.0, **PW)
    b = tune_iga(model, "sine", seed=7, duration_s=10.0, **PW)
    c = tune_iga(model, "sine", seed=8, duration_s=10.0, **PW)
    assert [x.gains for x in a.candidates] == [x.gains for x in b.candidates]
    assert [x.cost for x in a.candidates] == [x.cost for x in b.candidates]
    assert [x.gains for x in a.candidates] != [x.gains for x in c.candidates]


def test_diverging_model_gets_a_finite_penalty() -> None:
    diverging = NarxMlp(1, 1, 0.02, w1=np.zeros((2, 2)), b1=np.zeros(2), w2=np.zeros(2),
                        b2=1.0, x_mean=np.zeros(2), x_std=np.ones(2), y_mean=0.0, y_std=1.0,
                        residual=True)
    res = tune_iga(diverging, "sine", seed=0, duration_s=10.0, **PW)
    assert all(c.cost == UNSTABLE_COST for c in res.candidates)
    json.dumps(res.to_dict(trajectories=True))  # NaN angles become null, still valid JSON


def test_progress_can_cancel(model: NarxMlp) -> None:
    class CancelledError(Exception):
        pass

    seen: list[int] = []

    def progress(generation: int, best_cost: float) -> None:
        seen.append(generation)
        assert np.isfinite(best_cost)
        if generation == 3:
            raise CancelledError

    with pytest.raises(CancelledError):
        tune_iga(model, "sine", progress=progress, duration_s=5.0, **PW)
    assert seen == [1, 2, 3]


def test_cmaes_uses_the_same_box_and_budget(model: NarxMlp) -> None:
    res = tune_cmaes(model, "sine", seed=0, duration_s=10.0, **PW)
    assert res.evaluations == PRESETS["first-session"].evaluation_budget
    assert res.optimizer == "cmaes"
    assert all(DEFAULT_BOX.contains(list(c.gains.as_tuple()))[0] for c in res.candidates)
    res = tune_cmaes(model, "sine", seed=0, duration_s=5.0, budget=13, n_candidates=3, **PW)
    assert res.evaluations == 13 and len(res.candidates) == 3


def test_unknown_preset_is_rejected(model: NarxMlp) -> None:
    with pytest.raises(ValueError, match="unknown IGA preset"):
        tune_iga(model, "sine", preset="weekly", **PW)
    with pytest.raises(ValueError, match="population >= 2"):
        IgaSettings(population=1, mutation_rate=0.5, generations=3)


def _model_file(tmp_path: Path, narx: NarxMlp) -> Path:
    from nmes.identification import PAPER, TrainedModel

    path = tmp_path / "model.nmes"
    path.write_bytes(TrainedModel(narx, PAPER, 0, ["test"], 0.0).to_bytes())
    return path


@pytest.mark.slow
def test_cli_prints_ranked_gains(tmp_path: Path, model: NarxMlp,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = _model_file(tmp_path, model)
    code = main(["tune", str(path), "--reference", "step", "--condition", "sci",
                 "--rho-min", "120", "--pw-upper", "300", "--seed", "3"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    costs = [c["cost"] for c in out["candidates"] if "source" not in c]  # the tuner's own
    assert len(costs) == 6 and costs == sorted(costs)
    assert out["condition"] == "sci" and out["evaluations"] == 32
    # the pipeline's recommendation, with its fallback among the candidates (nmes.recommend)
    rec = out["settings"]["recommendation"]
    assert [c.get("source") for c in out["candidates"]].count("fallback") == 1
    assert 0 <= rec["index"] < len(out["candidates"])
    # the CLI gives what the API gives for the same seed (the pipeline's box: the first
    # session's trust region, nmes.trust)
    api = tune_iga(model, "step", "sci", seed=3, box=tuning_box(), **PW)
    assert out["candidates"][0]["gains"] == api.to_dict()["candidates"][0]["gains"]


@pytest.mark.slow  # CMA-ES through the CLI; test_cmaes_uses_the_same_box_and_budget is fast
def test_cli_cmaes_and_errors(tmp_path: Path, model: NarxMlp,
                              capsys: pytest.CaptureFixture[str]) -> None:
    path = _model_file(tmp_path, model)
    args = ["tune", str(path), "--reference", "sine", "--rho-min", "120", "--pw-upper", "300"]
    assert main([*args, "--optimizer", "cmaes", "--budget", "10"]) == 0
    assert json.loads(capsys.readouterr().out)["evaluations"] == 10
    bad = tmp_path / "bad.nmes"
    bad.write_bytes(b"not a model")
    assert main(["tune", str(bad), *args[2:]]) == 2
    assert "cannot read the model" in capsys.readouterr().err
    assert main([*args[:4], "--rho-min", "350", "--pw-upper", "300"]) == 2
    assert "pw0_us" in capsys.readouterr().err


@pytest.mark.slow  # three CLI tunings; test_cli_prints_ranked_gains stays fast
def test_cli_box_and_pw_variation_weight(tmp_path: Path, model: NarxMlp,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    from nmes.tuning import DEFAULT_BOX, SPEC_BOX

    path = _model_file(tmp_path, model)
    args = ["tune", str(path), "--reference", "sine", "--rho-min", "120", "--pw-upper", "300",
            "--seed", "2"]
    assert main([*args, "--box", "spec", "--pw-variation-weight", "0"]) == 0
    out = json.loads(capsys.readouterr().out)
    api = tune_iga(model, "sine", seed=2, box=SPEC_BOX, pw_variation_weight=0.0, **PW)
    assert [c["gains"] for c in out["candidates"]] == \
        [c["gains"] for c in api.to_dict()["candidates"]]
    # the SPEC box reaches where the default box cannot
    default = tune_iga(model, "sine", seed=2, box=DEFAULT_BOX, **PW)
    assert [c["gains"] for c in out["candidates"]] != \
        [c["gains"] for c in default.to_dict()["candidates"]]
    assert main([*args, "--pw-variation-weight", "-1"]) == 2
    assert "--pw-variation-weight must be >= 0" in capsys.readouterr().err


def test_pw_variation_per_s() -> None:
    t = np.arange(101) * 0.01  # 1 s
    flat = np.full(101, 150.0)
    # 0 -> 300 -> 0 us once in 1 s with a 300 us bound: variation 600 us = 2 bounds per s
    sweep = np.concatenate([np.linspace(0.0, 300.0, 51), np.linspace(300.0, 0.0, 51)[1:]])
    np.testing.assert_allclose(pw_variation_per_s(t, np.stack([flat, sweep]), 300.0), [0.0, 2.0])
    with pytest.raises(ValueError, match="one length"):
        pw_variation_per_s(t, flat[:-1], 300.0)
    with pytest.raises(ValueError, match="pw_upper_us"):
        pw_variation_per_s(t, flat, 0.0)


def test_tuning_cost_adds_the_weighted_pw_variation(model: NarxMlp) -> None:
    gains = np.array([[1.0, 2.0, 30.0, 5.0], [4.0, 5.0, 40.0, 8.0]])
    res = simulate_closed_loop(model, gains, "sine", duration_s=10.0, **PW)
    j = result_cost(res, transient_s_of("sine")).cost
    tv = pw_variation_per_s(res.t_s, res.pw_us, PW["pw_upper_us"])
    assert np.all(tv > 0)
    plain = tuning_cost(res, transient_s_of("sine"), PW["pw_upper_us"], 0.0)
    np.testing.assert_array_equal(plain.cost, j)
    weighted = tuning_cost(res, transient_s_of("sine"), PW["pw_upper_us"])
    np.testing.assert_allclose(weighted.cost, j + PW_VARIATION_WEIGHT_DEG * tv)
    with pytest.raises(ValueError, match="pw_variation_weight"):
        tuning_cost(res, transient_s_of("sine"), PW["pw_upper_us"], -1.0)


def test_unstable_runs_keep_their_penalty_whatever_the_pw_variation() -> None:
    diverging = NarxMlp(1, 1, 0.02, w1=np.zeros((2, 2)), b1=np.zeros(2), w2=np.zeros(2),
                        b2=1.0, x_mean=np.zeros(2), x_std=np.ones(2), y_mean=0.0, y_std=1.0,
                        residual=True)
    res = simulate_closed_loop(diverging, [[1.0, 2.0, 30.0, 5.0]], "sine", duration_s=10.0, **PW)
    assert tuning_cost(res, transient_s_of("sine"), PW["pw_upper_us"]).cost[0] == UNSTABLE_COST


def test_non_tracking_runs_are_ranked_by_j_alone(model: NarxMlp) -> None:
    # a reference far above what the model can reach: no gain set ever comes within the band
    gains = np.array([[0.6, 1.1, 16.0, 1.1], [4.0, 5.0, 40.0, 8.0]])
    res = simulate_closed_loop(model, gains, np.full(2000, 170.0), **PW)
    tc = tuning_cost(res, transient_s_of("step"), PW["pw_upper_us"])
    assert not np.any(tc.breakdown.tracking | tc.breakdown.unstable)
    assert np.all(tc.pw_variation_per_s > 0)
    np.testing.assert_array_equal(tc.cost, tc.breakdown.cost)
    # with the box: the distance to its centre ranks them, the centre first
    centre = DEFAULT_BOX.lo + 0.5 * DEFAULT_BOX.width
    gains = np.vstack([gains, centre])
    res = simulate_closed_loop(model, gains, np.full(2000, 170.0), **PW)
    tc = tuning_cost(res, transient_s_of("step"), PW["pw_upper_us"], box=DEFAULT_BOX)
    np.testing.assert_allclose(tc.cost, NON_TRACKING_COST + NON_TRACKING_CENTRE_WEIGHT_DEG
                               * centre_distance(gains, DEFAULT_BOX))
    assert np.argmin(tc.cost) == 2 and tc.cost[2] == NON_TRACKING_COST
    assert centre_distance(DEFAULT_BOX.hi, DEFAULT_BOX)[0] == pytest.approx(1.0)


def test_a_reference_out_of_reach_gives_moderate_gains(model: NarxMlp) -> None:
    # a bound of 2 us: the leg never gets near the step on the model, whatever the gains
    res = tune_iga(model, "step", seed=0, duration_s=10.0, pw0_us=1.0, pw_upper_us=2.0)
    assert all(c.cost >= NON_TRACKING_COST for c in res.candidates)
    far = [centre_distance(list(c.gains.as_tuple()), DEFAULT_BOX)[0] for c in res.candidates]
    assert far == sorted(far) and far[0] < 0.5


def test_candidates_report_the_cost_they_are_ranked_by(model: NarxMlp) -> None:
    res = tune_iga(model, "sine", seed=2, duration_s=10.0, **PW)
    assert res.settings["pw_variation_weight"] == PW_VARIATION_WEIGHT_DEG
    for c in res.candidates:
        j = c.rmse_deg + c.transient_rmse_deg
        assert c.pw_variation_per_s > 0
        assert c.cost == pytest.approx(j + PW_VARIATION_WEIGHT_DEG * c.pw_variation_per_s)
        assert c.to_dict()["pw_variation_per_s"] == c.pw_variation_per_s
    # weight 0: SPEC 5's J alone ranks the candidates
    plain = tune_iga(model, "sine", seed=2, duration_s=10.0, pw_variation_weight=0.0, **PW)
    assert all(c.cost == pytest.approx(c.rmse_deg + c.transient_rmse_deg)
               for c in plain.candidates)


# two tunings on a model; test_tuning_cost_adds_the_weighted_pw_variation stays fast
@pytest.mark.slow
def test_the_pw_variation_term_steers_the_tuner_to_smoother_pw(model: NarxMlp) -> None:
    kw = {"preset": "later-session", "duration_s": 20.0, "box": SPEC_BOX, **PW}
    smooth, plain = [], []
    for seed in range(3):
        smooth.append(tune_iga(model, "step", seed=seed, pw_variation_weight=100.0, **kw)
                      .best.pw_variation_per_s)
        plain.append(tune_iga(model, "step", seed=seed, pw_variation_weight=0.0, **kw)
                     .best.pw_variation_per_s)
    assert np.mean(smooth) < np.mean(plain)


@pytest.mark.slow
def test_cli_tunes_in_the_pipelines_trust_region_moved_by_safe_gains(
        tmp_path: Path, model: NarxMlp, capsys: pytest.CaptureFixture[str]) -> None:
    from nmes.trust import TRUST_ANCHORS
    from nmes.tuning import trust_region

    path = _model_file(tmp_path, model)
    args = ["tune", str(path), "--reference", "step", "--rho-min", "120", "--pw-upper", "300",
            "--seed", "4"]
    assert main(args) == 0  # default: the first session's trust region
    out = json.loads(capsys.readouterr().out)
    assert out["box"] == trust_region(TRUST_ANCHORS).to_dict()
    assert main([*args, "--safe-gains", "3", "4", "50", "2"]) == 0
    moved = json.loads(capsys.readouterr().out)
    region = trust_region([*TRUST_ANCHORS, (3.0, 4.0, 50.0, 2.0)])
    assert moved["box"] == region.to_dict()
    gains = np.array([[c["gains"][n] for n in ("alpha1", "alpha2", "ks", "beta")]
                      for c in moved["candidates"]])
    assert np.all(region.contains(gains))
    assert main([*args, "--box", "spec", "--safe-gains", "3", "4", "50", "2"]) == 2
    assert "--safe-gains applies to --box trust" in capsys.readouterr().err
    assert main([*args, "--safe-gains", "3", "-4", "50", "2"]) == 2
    assert "finite positive" in capsys.readouterr().err
    # with its recorded RMSE the safe run is the incumbent, as in the clinic's tuning job
    safe = ["--safe-gains", "3", "4", "50", "2"]
    assert main([*args, *safe, "--safe-rmse", "2.5"]) == 0
    note = json.loads(capsys.readouterr().out)["settings"]["incumbent"]
    assert note["gains"] == {"alpha1": 3.0, "alpha2": 4.0, "ks": 50.0, "beta": 2.0}
    assert note["recorded_rmse_deg"] == 2.5
    assert main([*args, *safe, "--safe-rmse", "2.5", "--safe-rmse", "3"]) == 2
    assert "one --safe-rmse per --safe-gains" in capsys.readouterr().err
    assert main([*args, *safe, "--safe-rmse", "-1"]) == 2
    assert "rmse_deg must be finite and >= 0" in capsys.readouterr().err
