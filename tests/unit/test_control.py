"""RISE law (SPEC section 3): replay of the study's recordings, batched == scalar, safe output."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nmes.control import (
    STIMULATOR_PW_LIMIT_US,
    RiseController,
    RiseControllerBatch,
    RiseGains,
)
from nmes.recordings import read_csv


def replay_rms_us(path: Path, gains: list[float]) -> float:
    """RMS difference between the recorded PW and RISE replayed on the recorded error."""
    rec = read_csv(path)
    ctrl = RiseController(*gains, pw0_us=rec.pw_us[0], pw_upper_us=rec.pw_us.max(),
                          ts_s=rec.ts_s, tau_s=0.0)
    pw = np.array([ctrl.step(math.radians(r), math.radians(a))
                   for r, a in zip(rec.ref_deg, rec.angle_deg, strict=True)])
    return float(np.sqrt(np.mean((pw - rec.pw_us) ** 2)))


def test_replay_reproduces_delivered_pw(recordings_dir: Path,
                                        recordings_index: list[dict[str, Any]]) -> None:
    rms = {e["file"]: replay_rms_us(recordings_dir / e["file"], e["gains_alpha1_alpha2_ks_beta"])
           for e in recordings_index}
    for name, value in sorted(rms.items()):
        print(f"{name:28s} replay PW RMS {value:6.1f} us")
    assert len(rms) == 8
    assert float(np.median(list(rms.values()))) <= 20.0
    assert max(rms.values()) <= 35.0


def test_replay_with_wrong_gains_is_worse(recordings_dir: Path) -> None:
    # The fit above must come from the law, not from any controller: swapped gains miss by far.
    right = replay_rms_us(recordings_dir / "P1_s1_sine_iga.csv", [2.61, 3.34, 48.94, 1.78])
    wrong = replay_rms_us(recordings_dir / "P1_s1_sine_iga.csv", [5.0, 7.0, 80.0, 8.0])
    assert wrong > 2 * right


def test_first_sample_delivers_pw0_plus_integral_only() -> None:
    ctrl = RiseController(1.0, 2.0, 30.0, 5.0, pw0_us=150, pw_upper_us=300, ts_s=0.005, tau_s=0.02)
    e1 = math.radians(10.0)
    pw = ctrl.step(e1, 0.0)
    # k = 0: d = 0, e2 = alpha1 e1, u = v = Ts ((ks+1) alpha2 e2 + beta)
    expected = 150 + 0.005 * (31 * 2.0 * e1 + 5.0)
    assert pw == round(expected)


def test_reset_restarts_the_run() -> None:
    ctrl = RiseController(2.0, 3.0, 40.0, 2.0, pw0_us=120, pw_upper_us=300)
    first = [ctrl.step(0.5, 0.1 * k) for k in range(50)]
    ctrl.reset()
    again = [ctrl.step(0.5, 0.1 * k) for k in range(50)]
    assert first == again


@pytest.mark.slow
def test_batched_equals_scalar_for_16_random_gain_sets() -> None:
    n = 16
    rng = np.random.default_rng(7)
    gains = np.column_stack([rng.uniform(0.5, 5, n), rng.uniform(1, 7, n),
                             rng.uniform(15, 80, n), rng.uniform(1, 8, n)])
    t = np.arange(2000) * 0.005
    ref = np.deg2rad(25 - 15 * np.cos(2 * np.pi * t / 10))
    angle = np.deg2rad(20 + 10 * np.sin(t) + rng.normal(0, 1.0, t.size))
    batch = RiseControllerBatch(gains, pw0_us=150, pw_upper_us=350, tau_s=0.02)
    scalars = [RiseController(*g, pw0_us=150, pw_upper_us=350, tau_s=0.02) for g in gains]
    for k in range(t.size):
        pw_batch = batch.step(ref[k], np.full(n, angle[k]))
        pw_scalar = np.array([c.step(ref[k], angle[k]) for c in scalars])
        np.testing.assert_allclose(pw_batch, pw_scalar, rtol=0, atol=1e-9)


def test_anti_windup_limits_integral_growth_under_saturation() -> None:
    kwargs: dict[str, Any] = {"pw0_us": 100, "pw_upper_us": 200, "tau_s": 0.02}
    plain = RiseController(2.0, 3.0, 40.0, 2.0, **kwargs)
    aw = RiseController(2.0, 3.0, 40.0, 2.0, anti_windup=True, **kwargs)
    for _ in range(2000):  # a leg that never moves: the error stays large, PW saturates
        plain.step(0.7, 0.0)
        aw.step(0.7, 0.0)
    assert plain.step(0.7, 0.0) == aw.step(0.7, 0.0) == 200
    # once the leg rises past the reference, the controller without windup leaves saturation sooner
    def ticks_to_leave(c: RiseController) -> int:
        for k in range(20000):
            if c.step(0.7, min(0.0005 * k, 1.4)) < 200:
                return k
        return 20000
    assert ticks_to_leave(aw) < ticks_to_leave(plain)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_invalid_gain_raises(bad: float) -> None:
    with pytest.raises(ValueError, match="alpha2"):
        RiseController(1.0, bad, 30.0, 5.0, pw0_us=100, pw_upper_us=300)
    with pytest.raises(ValueError, match="RISE gain"):
        RiseGains(1.0, 2.0, 30.0, bad)


@pytest.mark.parametrize(("pw0", "upper"), [(100, 0), (100, 401), (-1, 300), (350, 300),
                                            (math.nan, 300), (100, math.inf)])
def test_invalid_bounds_raise(pw0: float, upper: float) -> None:
    with pytest.raises(ValueError, match="pw"):
        RiseController(1.0, 2.0, 30.0, 5.0, pw0_us=pw0, pw_upper_us=upper)


def test_invalid_batch_shape_raises() -> None:
    with pytest.raises(ValueError, match="shape"):
        RiseControllerBatch(np.ones((3, 3)), pw0_us=100, pw_upper_us=300)
    with pytest.raises(ValueError, match="> 0"):
        RiseControllerBatch([[1.0, 2.0, -3.0, 4.0]], pw0_us=100, pw_upper_us=300)


gain = st.floats(min_value=1e-3, max_value=200.0)
angle = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                  st.floats(min_value=-2.0, max_value=2.0))


@settings(max_examples=200, deadline=None)
@given(gains=st.tuples(gain, gain, gain, gain),
       upper=st.floats(min_value=1.0, max_value=STIMULATOR_PW_LIMIT_US),
       pw0_frac=st.floats(min_value=0.0, max_value=1.0),
       samples=st.lists(st.tuples(angle, angle), min_size=1, max_size=60))
@pytest.mark.slow
def test_pw_always_within_bounds_and_never_nan(
    gains: tuple[float, float, float, float], upper: float, pw0_frac: float,
    samples: list[tuple[float, float]],
) -> None:
    ctrl = RiseController(*gains, pw0_us=pw0_frac * upper, pw_upper_us=upper)
    batch = RiseControllerBatch([gains], pw0_us=pw0_frac * upper, pw_upper_us=upper)
    for ref, theta in samples:
        pw = ctrl.step(ref, theta)
        pw_b = batch.step(ref, np.array([theta]))[0]
        assert pw == pw_b  # one arithmetic, whatever the input
        for value in (pw, pw_b):
            assert not math.isnan(value)
            assert 0.0 <= value <= upper
        if not (math.isfinite(ref) and math.isfinite(theta)) or not math.isfinite(ref - theta):
            assert pw == 0.0  # documented safe value: no stimulation
