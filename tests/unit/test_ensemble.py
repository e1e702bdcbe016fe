"""Ensembles of NARX models and the tuning that pays for their disagreement (issue 17)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from nmes.identification import CONFIGS, evaluate, train
from nmes.identification.ensemble import (
    ModelEnsemble,
    ensemble_report,
    load_models,
    train_ensemble,
)
from nmes.narx import NarxMlp
from nmes.protocols import CLOSED_LOOP_SEGMENT_S, CLOSED_LOOP_SEGMENTS, closed_loop_segments
from nmes.tuning import UNCERTAIN_SPREAD_DEG, robust_cost, simulate_gains, tune_iga
from tests.unit.test_identification import SMALL_FREE, synthetic_run
from tests.unit.test_simulation import first_order_model

PW = {"pw0_us": 120.0, "pw_upper_us": 300.0}


@pytest.fixture(scope="module")
def runs() -> list:
    return [synthetic_run(1, 8.0), synthetic_run(2, 8.0)]


@pytest.mark.slow  # trains three ensembles
def test_members_differ_and_one_seed_gives_one_ensemble(runs: list) -> None:
    a = train_ensemble(runs, SMALL_FREE, seed=3, members=3)
    b = train_ensemble(runs, SMALL_FREE, seed=3, members=3)
    assert len(a.members) == 3 and all(m.config == SMALL_FREE for m in a.members)
    for ma, mb in zip(a.narx, b.narx, strict=True):
        np.testing.assert_array_equal(ma.w1, mb.w1)
    assert not np.allclose(a.narx[0].w1, a.narx[1].w1)  # own initial weights and windows
    assert a.members[0].recording_ids == ["run1", "run2"]


@pytest.mark.slow  # trains an ensemble and a single model
def test_members_fit_the_data_like_a_single_model(runs: list) -> None:
    cfg = dataclasses.replace(SMALL_FREE, max_epochs=15)
    test = [synthetic_run(3, 8.0)]
    ens = train_ensemble(runs, cfg, seed=0, members=2)
    single = train(runs, cfg, seed=0)
    rmse_single = evaluate(single, runs, test).free_run["rmse_deg"]
    report = ensemble_report(ens, runs, test)
    assert report.free_run["members_max_rmse_deg"] < max(3.0 * rmse_single, 5.0)
    assert report.free_run["members_mean_rmse_deg"] <= report.free_run["members_max_rmse_deg"]


@pytest.mark.slow  # trains an ensemble
def test_round_trip_and_single_model_files(runs: list) -> None:
    ens = train_ensemble(runs, SMALL_FREE, seed=1, members=2)
    back = ModelEnsemble.from_bytes(ens.to_bytes())
    x = np.array([[150.0, 160.0, 5.0, 4.0]])
    for a, b in zip(ens.narx, back.narx, strict=True):
        assert a.predict(x)[0] == b.predict(x)[0]
    one = train(runs, SMALL_FREE, seed=1)
    assert len(load_models(one.to_bytes()).members) == 1
    data = bytearray(ens.to_bytes())
    data[-5] ^= 1
    with pytest.raises(ValueError, match="corrupted"):
        load_models(bytes(data))
    with pytest.raises(ValueError):
        load_models(b"garbage")


def test_unsupported_configurations_are_refused(runs: list) -> None:
    with pytest.raises(ValueError, match="free-run"):
        train_ensemble(runs, CONFIGS["paper"], members=2)
    with pytest.raises(ValueError, match="time_input"):
        train_ensemble(runs, dataclasses.replace(SMALL_FREE, time_input=True), members=2)


def test_robust_cost_is_mean_plus_k_std() -> None:
    costs = np.array([[1.0, 10.0], [3.0, 10.0]])
    np.testing.assert_allclose(robust_cost(costs, 0.0), [2.0, 10.0])
    np.testing.assert_allclose(robust_cost(costs, 2.0), [4.0, 10.0])
    np.testing.assert_allclose(robust_cost(costs[:1], 5.0), [1.0, 10.0])


def _shifted(model: NarxMlp, deg: float) -> NarxMlp:
    return dataclasses.replace(model, b2=model.b2 + deg / model.y_std)


@pytest.mark.slow  # two IGA tunings on ensembles
def test_tuner_reports_and_pays_for_disagreement() -> None:
    model = first_order_model()
    same = tune_iga([model, model], "step", seed=1, **PW)
    single = tune_iga(model, "step", seed=1, **PW)
    assert [c.gains for c in same.candidates] == [c.gains for c in single.candidates]
    assert same.best.cost_std == 0.0 and same.best.spread_deg == 0.0
    apart = [model, _shifted(model, 8.0)]
    spread = tune_iga(apart, "step", seed=1, uncertainty_k=1.0, **PW)
    d = spread.to_dict(trajectories=True)
    best = d["candidates"][0]
    assert best["members"] == 2 and best["cost_std"] > 0 and best["spread_deg"] > 0
    assert len(best["angle_spread_deg"]) == len(d["t_s"])
    assert best["uncertain"] == (best["spread_deg"] > UNCERTAIN_SPREAD_DEG)
    assert d["settings"]["members"] == 2 and d["settings"]["uncertainty_k"] == 1.0
    c = spread.best
    assert c.cost == pytest.approx(c.cost_mean + 1.0 * c.cost_std)


@pytest.mark.slow  # an IGA tuning on an ensemble
def test_simulate_gains_is_what_the_tuner_ranks() -> None:
    model = first_order_model()
    res = tune_iga([model, _shifted(model, 3.0)], "sine", seed=2, **PW)
    sim = simulate_gains([model, _shifted(model, 3.0)], res.best.gains.as_tuple(), "sine",
                         box=res.box, **PW)
    assert sim.cost[0] == pytest.approx(res.best.cost)
    np.testing.assert_allclose(sim.angle_deg[0], res.best.angle_deg)


def test_closed_loop_segments_are_short_safe_rise_runs() -> None:
    programs = closed_loop_segments(150.0, 230.0, "healthy")
    assert [p.reference for p in programs] == [r for r, _ in CLOSED_LOOP_SEGMENTS]
    assert sum(p.duration_s for p in programs) <= 20.0
    assert all(p.duration_s == CLOSED_LOOP_SEGMENT_S for p in programs)
    for p, (_, gains) in zip(programs, CLOSED_LOOP_SEGMENTS, strict=True):
        c = p.controller
        assert (c.pw0_us, c.pw_upper_us) == (150.0, 230.0)
        assert c.gains == gains
    # the bound holds whatever the angle says
    p = programs[1]
    pws = [p.tick(k * p.ts_s, angle) for k, angle in enumerate([-90.0] * 50 + [120.0] * 50)]
    assert min(pws) >= 0.0 and max(pws) <= 230.0
    with pytest.raises(ValueError):
        closed_loop_segments(150.0, 900.0, "healthy")


@pytest.mark.slow  # trains an ensemble through the CLI, then tunes with it
def test_identify_writes_the_ensemble_that_tune_and_simulate_read(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from nmes.recordings import write_csv
    from nmes_cli.main import main

    paths = []
    for i in range(2):
        p = tmp_path / f"r{i}.csv"
        write_csv(synthetic_run(i, 8.0), p)
        paths.append(str(p))
    out = tmp_path / "ensemble.nmes"
    assert main(["identify", "--train", paths[0], "--test", paths[1], "--json",
                 "--members", "2", "--out", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["members"] == 2 and "members_max_rmse_deg" in result["free_run"]
    ensemble = load_models(out.read_bytes())
    assert len(ensemble.members) == 2 and ensemble.recording_ids == ["r0"]
    pw = ["--rho-min", "120", "--pw-upper", "300"]
    assert main(["tune", str(out), "--reference", "step", *pw, "--seed", "1"]) == 0
    tuned = json.loads(capsys.readouterr().out)
    assert tuned["settings"]["members"] == 2
    best = tuned["candidates"][0]
    assert {"cost_std", "spread_deg", "uncertain"} <= set(best)
    # the pipeline's selection, exactly
    from nmes.pipeline import rank_gains
    from nmes.trust import tuning_box

    api = rank_gains(ensemble, reference="step", condition="healthy", rho_min_us=120.0,
                     pw_upper_us=300.0, preset="first-session", seed=1, box=tuning_box())
    assert best["gains"] == api.to_dict()["candidates"][0]["gains"]
    gains = [str(best["gains"][k]) for k in ("alpha1", "alpha2", "ks", "beta")]
    assert main(["simulate", str(out), "--reference", "step", "--gains", *gains, *pw,
                 "--json", "--duration-s", "20"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert {"rmse_deg", "tec_s", "spread_deg", "cost", "member_rmse_deg"} <= set(sim)
    assert sim["members"] == 2 and sim["duration_s"] == pytest.approx(20.0)
    assert main(["simulate", str(out), "--reference", "step", "--gains", "1", "2", "-3", "4",
                 *pw]) == 2
    assert "gain" in capsys.readouterr().err
    assert main(["simulate", str(tmp_path / "missing"), "--reference", "step", "--gains",
                 "1", "2", "3", "4", *pw]) == 2
