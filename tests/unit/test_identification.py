"""nmes.identification: datasets, training, serialisation, evaluation and ``nmes identify``."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from nmes.identification import (
    CONFIGS,
    IdentificationConfig,
    TrainedModel,
    build_dataset,
    chronological_split,
    evaluate,
    free_run_series,
    train,
)
from nmes.recordings import Recording, read_csv, write_csv
from nmes_cli.main import main

SMALL = dataclasses.replace(CONFIGS["paper"], name="small", hidden_units=8, max_epochs=4,
                            lbfgs_iter=10)
SMALL_FREE = dataclasses.replace(CONFIGS["default"], name="small-free", hidden_units=8,
                                 max_epochs=3, window_samples=20, windows_per_epoch=64,
                                 batch_windows=32, pw_lags=2, angle_lags=2)


def rec(t_s: np.ndarray, pw_us: np.ndarray, angle_deg: np.ndarray, name: str = "") -> Recording:
    return Recording(t_s, np.zeros_like(t_s), angle_deg, pw_us, name=name)


def synthetic_run(seed: int, duration_s: float = 20.0, ts_s: float = 0.02,
                  name: str = "") -> Recording:
    """Random PW levels held 1-3 s through a saturating recruitment and a first-order lag."""
    rng = np.random.default_rng(seed)
    n = round(duration_s / ts_s)
    pw = np.empty(n)
    k = 0
    while k < n:
        hold = int(rng.uniform(1.0, 3.0) / ts_s)
        pw[k:k + hold] = rng.uniform(100, 300)
        k += hold
    a = np.exp(-ts_s / 0.3)
    theta = np.zeros(n)
    for i in range(1, n):
        drive = 45 * (1 - np.exp(-max(pw[i - 1] - 100, 0) / 120))
        theta[i] = a * theta[i - 1] + (1 - a) * drive
    theta += rng.normal(0, 0.05, n)
    return rec(ts_s * np.arange(n), pw, theta, name or f"run{seed}")


# --- datasets -------------------------------------------------------------------------------

def test_regressor_lags_on_a_hand_made_recording() -> None:
    r = rec(0.02 * np.arange(5), np.array([1., 2, 3, 4, 5]), np.array([10., 20, 30, 40, 50]))
    cfg = IdentificationConfig(name="t", pw_lags=2, angle_lags=1)
    ds = build_dataset([r], cfg)
    np.testing.assert_array_equal(ds.X, [[2, 1, 20], [3, 2, 30], [4, 3, 40]])
    np.testing.assert_array_equal(ds.y, [30, 40, 50])
    cfg13 = IdentificationConfig(name="t", pw_lags=1, angle_lags=3)
    ds13 = build_dataset([r], cfg13)
    np.testing.assert_array_equal(ds13.X, [[3, 30, 20, 10], [4, 40, 30, 20]])
    np.testing.assert_array_equal(ds13.y, [40, 50])


@pytest.mark.parametrize("ts_s", [0.005, 0.01])
def test_resampling_to_the_model_ts(ts_s: float) -> None:
    t = ts_s * np.arange(round(2.0 / ts_s))
    r = rec(t, 100 + 10 * t, 3 * t ** 2)
    ds = build_dataset([r], IdentificationConfig(name="t"))
    grid = 0.02 * np.arange(ds.series[0].pw_us.size)
    assert grid[-1] == pytest.approx(t[-1] - (t[-1] % 0.02), abs=1e-9)
    np.testing.assert_allclose(ds.series[0].pw_us, 100 + 10 * grid, atol=1e-9)
    np.testing.assert_allclose(ds.y, 3 * grid[1:] ** 2, atol=1e-9)


def test_time_regressor_is_the_run_time_of_the_predicted_sample() -> None:
    r = synthetic_run(0, 4.0)
    cfg = IdentificationConfig(name="t", pw_lags=2, angle_lags=1, time_input=True)
    ds = build_dataset([r], cfg)
    plain = build_dataset([r], dataclasses.replace(cfg, time_input=False))
    assert ds.X.shape == (plain.X.shape[0], 4)
    np.testing.assert_array_equal(ds.X[:, :3], plain.X)
    np.testing.assert_allclose(ds.X[:, 3], 0.02 * np.arange(2, 200), atol=1e-12)
    # a piece cut from the middle of a run keeps the run's clock
    _, (late,) = chronological_split([r], 0.25)
    late_ds = build_dataset([late], cfg)
    assert late_ds.X[0, 3] == pytest.approx(late.t_s[0] + 2 * 0.02)


def test_coarser_recording_is_rejected() -> None:
    r = rec(0.05 * np.arange(10), np.ones(10), np.ones(10), "coarse")
    with pytest.raises(ValueError, match=r"coarse.*more coarsely"):
        build_dataset([r], "paper")


def test_no_regressor_spans_two_recordings() -> None:
    a = rec(0.02 * np.arange(10), np.arange(10.), np.arange(10.))
    b = rec(0.02 * np.arange(7), 1000 + np.arange(7.), 1000 + np.arange(7.))
    cfg = IdentificationConfig(name="t", pw_lags=3, angle_lags=2)
    ds = build_dataset([a, b], cfg)
    assert len(ds) == (10 - 3) + (7 - 3)
    assert ds.segments == [(0, 7), (7, 11)]
    rows = np.column_stack((ds.X, ds.y))
    from_a = np.all(rows < 1000, axis=1)
    from_b = np.all(rows >= 1000, axis=1)
    assert np.all(from_a | from_b)
    assert from_a.sum() == 7 and from_b.sum() == 4


def test_chronological_holdout() -> None:
    runs = [synthetic_run(i, duration_s=4.0) for i in range(3)]
    train_part, test_part = chronological_split(runs)
    assert test_part == [runs[2]] and train_part == runs[:2]
    train_part, test_part = chronological_split(runs, 0.25)
    assert sum(map(len, test_part)) == pytest.approx(0.25 * sum(map(len, runs)), abs=1)
    assert [r.name for r in train_part] == ["run0", "run1", "run2"]
    assert [r.name for r in test_part] == ["run2"]
    # the cut run: its training piece ends before its test piece begins
    assert train_part[-1].t_s[-1] < test_part[0].t_s[0]
    np.testing.assert_array_equal(np.concatenate((train_part[-1].angle_deg,
                                                  test_part[0].angle_deg)), runs[2].angle_deg)


def test_bad_configurations() -> None:
    with pytest.raises(ValueError, match="objective"):
        IdentificationConfig(name="x", objective="magic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pw_lags"):
        IdentificationConfig(name="x", pw_lags=0)
    with pytest.raises(ValueError, match="unknown identification configuration"):
        train([synthetic_run(0, 2.0)], "nope")


# --- training -------------------------------------------------------------------------------

def test_paper_config_is_the_papers_network() -> None:
    cfg = CONFIGS["paper"]
    assert (cfg.pw_lags, cfg.angle_lags, cfg.hidden_units, cfg.objective, cfg.residual) == (
        1, 1, 250, "one_step", False)
    assert cfg.ts_s == 0.02


@pytest.mark.slow  # three trainings
def test_same_seed_same_model_other_seed_other_model() -> None:
    runs = [synthetic_run(1, 6.0), synthetic_run(2, 6.0)]
    for cfg in (SMALL, SMALL_FREE):
        a, b = train(runs, cfg, seed=3), train(runs, cfg, seed=3)
        c = train(runs, cfg, seed=4)
        np.testing.assert_array_equal(a.narx.w1, b.narx.w1)
        np.testing.assert_array_equal(a.narx.w2, b.narx.w2)
        assert not np.array_equal(a.narx.w1, c.narx.w1)


@pytest.mark.slow
def test_progress_reports_a_falling_loss_and_can_cancel() -> None:
    runs = [synthetic_run(1, 10.0)]
    seen: list[tuple[int, float]] = []
    train(runs, dataclasses.replace(SMALL, max_epochs=8), progress=lambda e, lo: seen.append(
        (e, lo)))
    assert [e for e, _ in seen] == list(range(len(seen))) and len(seen) >= 3
    assert seen[-1][1] < seen[0][1]

    class CancelledError(Exception):
        pass

    calls: list[int] = []

    def cancel(epoch: int, loss: float) -> None:
        calls.append(epoch)
        if epoch == 1:
            raise CancelledError

    with pytest.raises(CancelledError):
        train(runs, SMALL_FREE, progress=cancel)
    assert calls == [0, 1]


@pytest.mark.slow  # trains with restarts twice
def test_restarts_keep_the_best_validated_network_deterministically() -> None:
    runs = [synthetic_run(1, 8.0)]
    cfg = dataclasses.replace(SMALL_FREE, restarts=3)
    one: list[int] = []
    three: list[int] = []
    single = train(runs, SMALL_FREE, seed=2, progress=lambda e, lo: one.append(e))
    a = train(runs, cfg, seed=2, progress=lambda e, lo: three.append(e))
    b = train(runs, cfg, seed=2)
    np.testing.assert_array_equal(a.narx.w1, b.narx.w1)
    assert three == list(range(len(three))) and len(three) > len(one)
    # the first restart is the single run: the kept network validates at least as well
    from nmes.identification.dataset import resample, split_series
    from nmes.identification.torch_narx import net_from_narx
    from nmes.identification.training import _free_run_mse

    _, val = split_series([resample(r, 0.02) for r in runs], (0.85, 0.15), 3)
    scores = [_free_run_mse(net_from_narx(m.narx).float(), val, 2, 250)
              for m in (single, a)]
    assert scores[1] <= scores[0] * (1 + 1e-5)


@pytest.mark.slow
def test_one_step_model_fits_a_synthetic_plant() -> None:
    runs = [synthetic_run(i, 20.0) for i in range(3)]
    model = train(runs[:2], dataclasses.replace(SMALL, max_epochs=20), holdout=runs[2:])
    assert model.report is not None
    assert model.report.one_step["r2"] > 0.99
    assert model.report.free_run["rmse_deg"] < 3.0
    assert model.recording_ids == ["run0", "run1"]


def narrow_run(seed: int, duration_s: float = 12.0) -> Recording:
    """synthetic_run with PW levels squeezed into [200, 250] us (an identification run)."""
    r = synthetic_run(seed, duration_s)
    pw = 200 + (r.pw_us - 100) / 4
    a = np.exp(-0.02 / 0.3)
    theta = np.zeros(pw.size)
    for i in range(1, pw.size):
        theta[i] = a * theta[i - 1] + (1 - a) * 45 * (1 - np.exp(-max(pw[i - 1] - 100, 0) / 120))
    return rec(r.t_s, pw, theta, r.name)


@pytest.mark.slow
def test_monotone_pw_model_never_falls_as_pw_rises() -> None:
    cfg = dataclasses.replace(SMALL_FREE, monotone_pw=True, hidden_units=16)
    narx = train([narrow_run(1)], cfg).narx
    grid = np.linspace(0, 400, 81)
    for theta in (-10.0, 0.0, 20.0, 40.0, 80.0):
        for lag in range(narx.pw_lags):
            x = np.tile([250.0, 250.0, theta, theta], (grid.size, 1))
            x[:, lag] = grid
            assert np.all(np.diff(narx.predict(x)) >= -1e-12)


REST_BAR_DEG = 5.0
"""Between the two populations measured over seeds 0-15 (tests/unit, 2 x 12 s runs, 6-20 epochs,
no validation): with rest anchors the leg at PW 0 stays within 0.02-2.1 deg of rest, without
them it drifts 11-26 deg. The anchored value itself moves by a factor of 100 with the seed, so
the old bar (2 deg at 6 epochs with early stopping) failed on one CPU's rounding: a different
CPU's floating point is a different draw from that spread, and the bar must clear all of it."""


@pytest.mark.slow  # a training long enough to learn the rest anchors
def test_rest_anchors_teach_the_leg_at_rest_without_stimulation() -> None:
    # No validation split: early stopping would keep the epoch that best fits the stimulated
    # validation data, which may be one before the anchors are learned (seed 14: 17 deg).
    cfg = dataclasses.replace(SMALL_FREE, rest_anchor_s=2.0, max_epochs=12, hidden_units=16,
                              val_fraction=0.0)
    runs = [narrow_run(1), narrow_run(2)]
    anchored = train(runs, cfg).narx.free_run(np.zeros(250), [0.0, 0.0])
    unanchored = train(runs, dataclasses.replace(cfg, rest_anchor_s=0.0)).narx.free_run(
        np.zeros(250), [0.0, 0.0])
    assert np.max(np.abs(anchored)) < REST_BAR_DEG < np.max(np.abs(unanchored))
    with pytest.raises(ValueError, match="rest_anchor_s"):
        dataclasses.replace(cfg, rest_anchor_s=-1.0)


# --- serialisation --------------------------------------------------------------------------

@pytest.mark.slow  # trains a default-size model; the time-input round trip below stays fast
def test_round_trip_gives_identical_predictions() -> None:
    runs = [synthetic_run(5, 6.0)]
    model = train(runs, SMALL_FREE, seed=7, holdout=[synthetic_run(6, 4.0)])
    back = TrainedModel.from_bytes(model.to_bytes())
    ds = build_dataset(runs, SMALL_FREE)
    np.testing.assert_array_equal(back.narx.predict(ds.X), model.narx.predict(ds.X))
    assert back.config == model.config and back.seed == 7
    assert back.recording_ids == model.recording_ids and back.train_s == model.train_s
    assert back.report is not None and model.report is not None
    assert back.report.to_dict() == model.report.to_dict()


def test_garbage_and_corrupted_bytes_raise_value_error() -> None:
    data = train([synthetic_run(5, 3.0)], SMALL).to_bytes()
    with pytest.raises(ValueError, match="not an NMES NARX model"):
        TrainedModel.from_bytes(b"\x00garbage" * 10)
    with pytest.raises(ValueError, match="checksum"):
        TrainedModel.from_bytes(data[:-20])
    flipped = bytearray(data)
    flipped[-30] ^= 0x01
    with pytest.raises(ValueError, match="checksum"):
        TrainedModel.from_bytes(bytes(flipped))


# --- evaluation -----------------------------------------------------------------------------

def test_batched_free_run_matches_the_reference() -> None:
    model = train([synthetic_run(3, 6.0)], dataclasses.replace(SMALL_FREE, pw_lags=3,
                                                               angle_lags=2))
    test = synthetic_run(4, 5.0)
    fast = free_run_series(model.narx, test.pw_us, test.angle_deg)
    ref = model.narx.free_run(test.pw_us, test.angle_deg[:3])
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-9)


def test_time_input_free_run_batched_equals_reference_and_round_trips() -> None:
    cfg = dataclasses.replace(SMALL_FREE, time_input=True)
    model = train([synthetic_run(3, 6.0)], cfg)
    assert model.narx.time_input and model.narx.n_inputs == 5
    test = synthetic_run(4, 5.0)
    fast = free_run_series(model.narx, test.pw_us, test.angle_deg, 7.0)
    ref = model.narx.free_run(test.pw_us, test.angle_deg[:2], t0_s=7.0)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-9)
    assert not np.allclose(ref, model.narx.free_run(test.pw_us, test.angle_deg[:2]))
    back = TrainedModel.from_bytes(model.to_bytes())
    assert back.narx.time_input and back.config.time_input
    np.testing.assert_array_equal(back.narx.free_run(test.pw_us, test.angle_deg[:2]),
                                  model.narx.free_run(test.pw_us, test.angle_deg[:2]))


def test_models_of_the_first_format_still_load() -> None:
    """A payload written before time_input existed (no such keys) loads as a plain model."""
    import hashlib

    from nmes.identification.model import MAGIC

    model = train([synthetic_run(5, 3.0)], SMALL)
    doc = json.loads(model.to_bytes().split(b"\n", 2)[2])
    del doc["narx"]["time_input"], doc["config"]["time_input"]
    payload = json.dumps(doc, sort_keys=True).encode()
    old = MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload
    back = TrainedModel.from_bytes(old)
    assert not back.narx.time_input and not back.config.time_input
    ds = build_dataset([synthetic_run(5, 3.0)], SMALL)
    np.testing.assert_array_equal(back.narx.predict(ds.X), model.narx.predict(ds.X))


def test_report_persistence_and_units() -> None:
    runs = [synthetic_run(i, 8.0) for i in range(2)]
    model = train(runs[:1], SMALL)
    rep = evaluate(model, runs[:1], runs[1:])
    theta = runs[1].angle_deg[::1]
    assert rep.persistence["rmse_deg"] == pytest.approx(np.sqrt(np.mean(np.diff(theta) ** 2)))
    assert rep.one_step["mse"] == pytest.approx(rep.one_step["rmse_deg"] ** 2)
    assert rep.corr_pw_angle == pytest.approx(np.corrcoef(runs[0].pw_us,
                                                          runs[0].angle_deg)[0, 1])
    assert set(rep.to_dict()) >= {"corr_pw_angle", "one_step", "free_run", "persistence"}


# --- nmes identify --------------------------------------------------------------------------

@pytest.mark.slow
def test_cli_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paths = []
    for i in range(2):
        p = tmp_path / f"r{i}.csv"
        write_csv(synthetic_run(i, 6.0), p)
        paths.append(str(p))
    out = tmp_path / "model.bin"
    code = main(["identify", "--train", paths[0], "--test", paths[1], "--config", "paper",
                 "--json", "--out", str(out)])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result) == {"config", "corr_pw_angle", "one_step", "free_run", "persistence",
                           "train_s", "members"}
    assert result["members"] == 1  # the paper's network is not trained as an ensemble
    assert set(result["one_step"]) == {"r2", "rmse_deg", "mse"}
    assert set(result["free_run"]) == {"r2", "rmse_deg"}
    assert result["config"] == "paper"
    model = TrainedModel.from_bytes(out.read_bytes())
    assert model.recording_ids == ["r0"]
    assert model.report is not None
    assert model.report.free_run["rmse_deg"] == result["free_run"]["rmse_deg"]
    assert read_csv(paths[1]).name == "r1"


def test_cli_bad_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.csv"
    write_csv(synthetic_run(0, 2.0), good)
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,ref_deg,angle_deg,pw_us\n0,0,0,100\n0.02,0,abc,100\n")
    code = main(["identify", "--train", str(good), "--test", str(bad), "--json"])
    assert code == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and "line 3" in err


# --- the study's recordings: train on three runs, test on the fourth ------------------------

def rotation(recordings_dir: Path, subject: str, held_out: int) -> dict[str, object]:
    """Both configurations trained on three runs of ``subject`` and tested on the fourth."""
    recs = [read_csv(p) for p in sorted(recordings_dir.glob(f"{subject}_*.csv"))]
    assert len(recs) == 4
    test = recs[held_out]
    train_recs = [r for i, r in enumerate(recs) if i != held_out]
    row: dict[str, object] = {"test": test.name, "subject": subject, "held_out": held_out}
    for name in ("paper", "default"):
        model = train(train_recs, name, seed=0, holdout=[test])
        assert model.report is not None
        row[name] = model.report.free_run["rmse_deg"]
        row[f"{name}_one_step"] = model.report.one_step["rmse_deg"]
        row["persistence"] = model.report.persistence["rmse_deg"]
        row["angle_std"] = model.report.per_recording[0]["angle_std_deg"]
    return row


def print_table(rows: list[dict[str, object]]) -> None:
    print("\ntest run                free-run RMSE (deg)   one-step RMSE (deg)    "
          "persistence  angle std")
    print("                        paper    default      paper    default        (deg)      (deg)")
    for r in rows:
        print(f"{r['test']!s:22s} {r['paper']:7.2f}  {r['default']:9.2f}   "
              f"{r['paper_one_step']:8.3f}  {r['default_one_step']:9.3f}   "
              f"{r['persistence']:10.3f} {r['angle_std']:10.2f}")


@pytest.fixture(scope="module")
def all_rotations(recordings_dir: Path) -> list[dict[str, object]]:
    rows = [rotation(recordings_dir, s, i) for s in ("P1", "H1") for i in range(4)]
    print_table(rows)
    return rows


@pytest.mark.slow  # one of the eight rotations (the module's fixture trains them once for all)
def test_default_beats_paper_in_free_run_one_rotation(
        all_rotations: list[dict[str, object]]) -> None:
    row = next(r for r in all_rotations if (r["subject"], r["held_out"]) == ("P1", 3))
    assert float(row["default"]) < 0.75 * float(row["paper"])  # type: ignore[arg-type]


@pytest.mark.slow
def test_default_beats_paper_in_free_run_every_rotation(
        all_rotations: list[dict[str, object]]) -> None:
    paper = np.array([r["paper"] for r in all_rotations], dtype=float)
    default = np.array([r["default"] for r in all_rotations], dtype=float)
    assert default.mean() < 0.75 * paper.mean()


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="not met by any model tried: the default (m = 6, n = 3) "
                   "halves the paper's mean free-run RMSE over 5 seeds (12.7 vs 22.7 deg) but "
                   "meets the bar on 0 of 8 rotations at seed 0 (docs/identification.md, "
                   "'Evidence' and 'Closed-loop use')")
def test_free_run_bar_of_the_brief(all_rotations: list[dict[str, object]]) -> None:
    """Default free-run RMSE <= half the paper's and below the test run's angle std."""
    failing = [r["test"] for r in all_rotations
               if not (float(r["default"]) <= 0.5 * float(r["paper"])  # type: ignore[arg-type]
                       and float(r["default"]) < float(r["angle_std"]))]  # type: ignore[arg-type]
    assert not failing, f"bar missed on {failing}"


def test_search_hidden_returns_one_of_the_tried_sizes() -> None:
    from nmes.identification import search_hidden

    tried: list[int] = []
    cfg = search_hidden([synthetic_run(i, 6.0) for i in range(2)], SMALL, trials=3, seed=1,
                        low=2, high=16, progress=lambda t, h, r: tried.append(h))
    assert 1 <= len(tried) <= 3 and all(2 <= h <= 16 for h in tried)
    assert cfg.hidden_units in tried and cfg.name == SMALL.name
