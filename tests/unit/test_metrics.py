"""Metrics of SPEC section 6 on the study's recordings and on constructed runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from nmes.metrics import (
    avstd_op_deg,
    model_tracking,
    mse,
    pearson_corr,
    r2_score,
    rmse_deg,
    run_metrics,
    tec_s,
)
from nmes.references import sine_deg

# The paper's Tables 2 and 3 for the runs in ../shared/data: RMSE (deg), TEC (s), AvStd OP (deg).
PAPER = {
    "P1_s1_sine_empirical.csv": (9.147, 30, None),
    "P1_s1_sine_iga.csv": (2.984, 30, None),
    "P1_s1_step_empirical.csv": (10.995, 30, (29.44, 6.03)),
    "P1_s1_step_iga.csv": (5.978, 25, (29.88, 3.25)),
    "H1_s5_sine_empirical.csv": (6.383, 60, None),
    "H1_s5_sine_iga.csv": (3.562, 60, None),
    "H1_s5_step_empirical.csv": (6.887, 60, (39.94, 5.88)),
    "H1_s5_step_iga.csv": (4.425, 60, (40.01, 1.34)),
}


def nmes_metrics_json(path: Path, capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    """What ``nmes metrics --json PATH`` prints (in this process: the command's own process
    is :func:`test_nmes_metrics_names_the_bad_line`'s)."""
    from nmes_cli.main import main

    capsys.readouterr()
    assert main(["metrics", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert len(out.strip().splitlines()) == 1  # exactly one JSON object
    return json.loads(out)  # type: ignore[no-any-return]


@pytest.mark.parametrize("name", sorted(PAPER))
def test_nmes_metrics_reproduces_index_and_paper(
    name: str, recordings_dir: Path, recordings_index: list[dict[str, Any]],
    capsys: pytest.CaptureFixture[str],
) -> None:
    entry = next(e for e in recordings_index if e["file"] == name)
    got = nmes_metrics_json(recordings_dir / name, capsys)
    paper_rmse, paper_tec, paper_op = PAPER[name]
    assert set(got) == {"reference", "rmse_deg", "tec_s", "avstd_op_deg", "duration_s"}
    assert got["reference"] == entry["trajectory"]
    assert abs(got["rmse_deg"] - entry["rmse_recomputed_deg"]) <= 0.01
    assert abs(got["rmse_deg"] - paper_rmse) <= 0.6
    # runs were stopped by hand once tracking was lost, so the run length is the paper's TEC
    assert got["tec_s"] == pytest.approx(got["duration_s"])
    assert abs(got["duration_s"] - paper_tec) <= 0.6
    if paper_op is None:
        assert got["avstd_op_deg"] is None
    else:
        assert abs(got["avstd_op_deg"][0] - paper_op[0]) <= 0.3
        assert abs(got["avstd_op_deg"][1] - paper_op[1]) <= 0.3


def test_nmes_metrics_names_the_bad_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,ref_deg,angle_deg,pw_us\n0,1,2,3\n0.01,1,nan,3\n")
    proc = subprocess.run([sys.executable, "-m", "nmes_cli.main", "metrics", str(bad)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "line 3" in proc.stderr and "angle_deg" in proc.stderr


T = np.arange(3000) * 0.01  # 30 s at 100 Hz


def test_rmse_of_a_known_offset() -> None:
    ref = sine_deg(T)
    assert rmse_deg(ref, ref - 3.0) == pytest.approx(3.0)


def test_tec_is_run_length_when_tracking_holds() -> None:
    ref = sine_deg(T)
    assert tec_s(T, ref, ref + 4.9) == pytest.approx(30.0)


def test_tec_is_first_instant_of_a_5s_loss() -> None:
    ref = sine_deg(T)
    angle = ref.copy()
    angle[(T >= 12.0) & (T < 14.0)] -= 8.0   # a 2 s loss is forgiven
    angle[T >= 20.0] -= 8.0                  # lost from 20 s to the end (10 s)
    assert tec_s(T, ref, angle) == pytest.approx(20.0)


def test_tec_ignores_a_loss_shorter_than_5s_at_the_end() -> None:
    ref = sine_deg(T)
    angle = ref.copy()
    angle[T >= 26.0] -= 8.0                  # only 4 s left: still the run length
    assert tec_s(T, ref, angle) == pytest.approx(30.0)


def test_tec_counts_loss_only_after_the_leg_first_tracked() -> None:
    ref = np.full_like(T, 30.0)
    angle = np.minimum(T * 3.0, 30.0)        # reaches 25 deg (within 5) at 8.3 s
    assert tec_s(T, ref, angle) == pytest.approx(30.0)


def _tec_by_sample_s(t: np.ndarray, ref: np.ndarray, angle: np.ndarray) -> float | None:
    """SPEC 6's TEC walked sample by sample (the definition the vectorised one must match)."""
    step = float(np.median(np.diff(t)))
    outside = np.abs(ref - angle) > 5.0
    if outside.all():
        return None
    run_start = None
    for k in range(int(np.flatnonzero(~outside)[0]), t.size):
        if not outside[k]:
            run_start = None
            continue
        run_start = k if run_start is None else run_start
        if t[k] + step - t[run_start] >= 5.0 - 1e-9:
            return float(t[run_start] - t[0])
    return float(t[-1] - t[0] + step)


@pytest.mark.parametrize("seed", range(40))
def test_tec_matches_the_sample_by_sample_definition(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = 3.0 + np.cumsum(rng.uniform(0.004, 0.006, 2000))   # a jittered 200 Hz clock, 10 s
    ref = 20.0 + 10.0 * np.sin(t)
    # excursions of random length far out of the band: some past 5 s, some at the very end
    angle = ref + rng.normal(0.0, 1.0, t.size)
    for start in rng.integers(0, t.size, rng.integers(0, 6)):
        angle[start:start + int(rng.integers(1, 1600))] = ref[0] + 30.0
    assert tec_s(t, ref, angle) == _tec_by_sample_s(t, ref, angle)


def test_never_tracked_is_nc() -> None:
    ref = np.full_like(T, 40.0)
    m = run_metrics("step", T, ref, np.zeros_like(T))
    assert m.tec_s is None and m.rmse_deg is None and m.avstd_op_deg is None


def test_avstd_op_uses_the_angle_after_5s() -> None:
    angle = np.where(T < 5.0, 0.0, 40.0 + np.where(np.arange(T.size) % 2, 1.0, -1.0))
    mean, std = avstd_op_deg(T, angle)
    assert mean == pytest.approx(40.0, abs=1e-3) and std == pytest.approx(1.0, abs=1e-3)
    with pytest.raises(ValueError, match="before 5 s"):
        avstd_op_deg(T[:100], angle[:100])


def test_identification_metrics() -> None:
    x = np.linspace(0, 1, 100)
    assert pearson_corr(x, 2 * x + 1) == pytest.approx(1.0)
    assert pearson_corr(x, -x) == pytest.approx(-1.0)
    assert r2_score(x, x) == 1.0
    assert r2_score(x, np.full_like(x, x.mean())) == pytest.approx(0.0)
    assert mse(x, x + 0.5) == pytest.approx(0.25)


def test_mismatched_lengths_raise() -> None:
    with pytest.raises(ValueError, match="one length"):
        rmse_deg([1.0, 2.0], [1.0])


def test_model_tracking_is_the_clinics_judgement() -> None:
    t = np.arange(0.0, 60.0, 0.005)
    ref = sine_deg(t)
    assert model_tracking(t, ref, ref, "sine").tracks is True
    # a flat 22 deg answer to the 10-40 deg sine touches the band twice per period: no
    flat = model_tracking(t, ref, np.full_like(t, 22.0), "sine")
    assert flat.tracks is False and flat.in_band_fraction is not None
    assert flat.in_band_fraction < 0.8
    # 4 deg off everywhere is inside the band; 6 deg off never is (NC: no TEC)
    assert model_tracking(t, ref, ref + 4.0, "sine").model_rmse_deg == pytest.approx(4.0)
    assert model_tracking(t, ref, ref + 4.0, "sine").tracks
    off = model_tracking(t, ref, ref + 6.0, "sine")
    assert off.tracks is False and off.model_tec_s is None
    # the transient is skipped: a start 10 deg off for 2 s still tracks
    late = ref + np.where(t < 2.0, 10.0, 0.0)
    assert model_tracking(t, ref, late, "sine").tracks
    # a diverged model does not track; nothing stored (or another length) is no judgement
    diverged = model_tracking(t.tolist(), ref.tolist(), [None, *ref[1:].tolist()], "sine")
    assert diverged.tracks is False and diverged.in_band_fraction == 0.0
    assert model_tracking(t, ref, None, "sine").tracks is None
    assert model_tracking(t, ref, ref[:-1], "sine").to_dict() == {
        "tracks": None, "in_band_fraction": None, "model_tec_s": None, "model_rmse_deg": None}
