"""The virtual knee (SPEC section 7): seeded, rate independent, physically sensible."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from nmes.control import RiseController
from nmes.plant import STEP_S, KneeParams, VirtualKnee
from nmes.protocols import ControlledRun, execute


def quiet(name: str, seed: int, **changes: float) -> VirtualKnee:
    """A preset individual without spasms (so energy and tremor checks see only the model)."""
    knee = VirtualKnee.from_preset(name, seed)
    return VirtualKnee(replace(knee.params, spasm_rate_per_min=0.0, **changes), seed)


def drive(knee: VirtualKnee, pws: list[float], dt_s: float, hold_s: float) -> list[float]:
    """Hold each PW for ``hold_s`` in calls of ``dt_s``; the true angle after each hold."""
    out = []
    for pw in pws:
        knee.set_pw(pw)
        for _ in range(round(hold_s / dt_s)):
            knee.advance(dt_s)
        out.append(knee.true_angle_deg)
    return out


def test_same_seed_same_individual_and_run() -> None:
    a, b = VirtualKnee.from_preset("sci", 7), VirtualKnee.from_preset("sci", 7)
    assert a.params == b.params
    reads_a, reads_b = [], []
    for knee, reads in ((a, reads_a), (b, reads_b)):
        for k in range(2000):
            knee.set_pw(250.0 if k < 1200 else 0.0)
            knee.advance(0.005)
            reads.append(knee.read_angle_deg())
    assert reads_a == reads_b
    assert a.spasm_log == b.spasm_log


def test_different_seeds_differ() -> None:
    params = [VirtualKnee.from_preset("healthy", s).params for s in range(5)]
    assert len({p.max_torque_nm for p in params}) == 5
    assert len({p.pw_threshold_us for p in params}) == 5


def test_unknown_preset_lists_presets() -> None:
    with pytest.raises(ValueError, match=r"healthy.*sci"):
        VirtualKnee.from_preset("athlete", 0)


def test_advance_rate_independence() -> None:
    pws = [0.0, 180.0, 230.0, 120.0, 0.0, 300.0]
    fine = drive(VirtualKnee.from_preset("healthy", 3), pws, 0.005, 1.0)
    coarse = drive(VirtualKnee.from_preset("healthy", 3), pws, 0.020, 1.0)
    odd = drive(VirtualKnee.from_preset("healthy", 3), pws, 0.0125, 1.0)
    assert fine == coarse
    assert np.allclose(fine, odd, atol=1e-9)
    assert max(abs(a) for a in fine) > 5.0  # the leg did move


def test_time_accumulates() -> None:
    knee = VirtualKnee.from_preset("healthy", 0)
    for _ in range(400):
        knee.advance(0.0025)
    knee.rest(30.0)
    assert knee.time_s == pytest.approx(31.0, abs=STEP_S)


def test_pw_clamp() -> None:
    knee = VirtualKnee.from_preset("healthy", 0)
    knee.set_pw(550.0)
    assert knee.pw_us == 400.0
    knee.set_pw(-20.0)
    assert knee.pw_us == 0.0
    knee.set_pw(200.0)
    knee.set_pw(float("nan"))
    assert knee.pw_us == 0.0
    knee.set_pw(200.0)
    knee.stop()
    assert knee.pw_us == 0.0


def mechanical_energy_j(knee: VirtualKnee) -> float:
    p: KneeParams = knee.params
    theta = math.radians(knee.true_angle_deg)
    omega = math.radians(knee.angular_velocity_deg_s)
    return (0.5 * p.inertia_kgm2 * omega**2 + p.gravity_nm * (1.0 - math.cos(theta))
            + 0.5 * p.stiffness_nm_per_rad * theta**2)


@pytest.mark.parametrize("name", ["healthy", "sci"])
def test_damping_dissipates_energy(name: str) -> None:
    knee = quiet(name, 11)
    knee.place(40.0)
    energy = [mechanical_energy_j(knee)]
    angles = []
    for _ in range(200):  # 10 s in 50 ms samples
        knee.advance(0.05)
        energy.append(mechanical_energy_j(knee))
        angles.append(knee.true_angle_deg)
    assert all(e1 <= e0 + 1e-9 for e0, e1 in itertools.pairwise(energy))
    assert min(angles) < -5.0  # it swings through rest, below it
    assert energy[-1] < 0.05 * energy[0]


@pytest.mark.slow
def test_fatigue_falls_under_stimulation_and_recovers_at_rest() -> None:
    knee = VirtualKnee.from_preset("sci", 2)
    assert knee.fatigue == 1.0
    knee.set_pw(280.0)
    knee.advance(20.0)
    tired = knee.fatigue
    assert knee.params.mu_min <= tired < 0.9
    knee.rest(60.0)
    assert tired < knee.fatigue < 1.0
    knee.rest(600.0)
    assert knee.fatigue > 0.99


def test_fresh_leg_reaches_more_than_a_tired_one() -> None:
    knee = quiet("sci", 4)
    knee.set_pw(270.0)
    knee.advance(3.0)
    fresh = knee.true_angle_deg
    knee.advance(30.0)
    assert knee.true_angle_deg < fresh - 3.0


def step_run_mean_pw(knee: VirtualKnee) -> float:
    ctrl = RiseController(2.72, 3.57, 47.12, 1.54, pw0_us=190.0, pw_upper_us=360.0)
    rec = execute(ControlledRun(ctrl, "step", "sci", duration_s=15.0), knee)
    return float(np.mean(rec.pw_us))


@pytest.mark.slow
def test_rest_between_runs_matters() -> None:
    rested, tired = quiet("sci", 5), quiet("sci", 5)
    first = step_run_mean_pw(rested)
    assert step_run_mean_pw(tired) == first  # same individual, same run
    rested.rest(180.0)
    tired.rest(2.0)
    after_rest, no_rest = step_run_mean_pw(rested), step_run_mean_pw(tired)
    assert abs(after_rest - first) < abs(no_rest - first)
    assert no_rest > first + 5.0  # a tired muscle needs more stimulation


def tremor_rms_deg(knee: VirtualKnee, seconds: float) -> float:
    """RMS of the true angle minus its 0.25 s moving mean: the 4-12 Hz part of the motion."""
    angles = []
    for _ in range(round(seconds / 0.002)):
        knee.advance(0.002)
        angles.append(knee.true_angle_deg)
    x = np.asarray(angles)
    smooth = np.convolve(x, np.ones(125) / 125, mode="same")
    return float(np.sqrt(np.mean((x - smooth)[125:-125] ** 2)))


def test_tremor_grows_with_fatigue() -> None:
    knee = quiet("sci", 6)
    knee.set_pw(275.0)
    knee.advance(1.5)
    fresh_mu = knee.fatigue
    early = tremor_rms_deg(knee, 2.0)
    knee.advance(60.0)
    late = tremor_rms_deg(knee, 2.0)
    assert knee.fatigue < fresh_mu - 0.2
    assert late > 2.0 * early > 0.0


def test_no_tremor_without_stimulation() -> None:
    knee = quiet("healthy", 6)
    knee.advance(1.0)
    assert tremor_rms_deg(knee, 2.0) == 0.0


@pytest.mark.slow  # minutes of simulated knee at 1 kHz
def test_spasms_follow_a_seeded_schedule() -> None:
    knees = [VirtualKnee.from_preset("sci", 9) for _ in range(2)]
    for knee in knees:
        knee.advance(600.0)
    log = knees[0].spasm_log
    assert log == knees[1].spasm_log
    assert len(log) >= 3
    assert all(0.3 <= d <= 2.0 for _, d, _ in log)
    starts = [s for s, _, _ in log]
    assert starts == sorted(starts)
    other = VirtualKnee.from_preset("sci", 10)
    other.advance(600.0)
    assert other.spasm_log != log


def test_spasm_moves_the_resting_leg() -> None:
    knee = VirtualKnee.from_preset("sci", 9)
    knee.advance(600.0)
    start, duration, _ = knee.spasm_log[0]
    probe = VirtualKnee.from_preset("sci", 9)
    probe.advance(start)
    peak = 0.0
    for _ in range(round(duration / 0.01)):
        probe.advance(0.01)
        peak = max(peak, abs(probe.true_angle_deg))
    assert peak > 1.0


def test_sensor_noise_is_unbiased_and_small() -> None:
    knee = VirtualKnee.from_preset("healthy", 1)
    reads = np.array([knee.read_angle_deg() for _ in range(5000)])
    sd = knee.params.sensor_noise_deg
    assert abs(reads.mean()) < 0.05
    assert reads.std() == pytest.approx(sd, rel=0.1)
    assert knee.true_angle_deg == 0.0


def test_more_current_recruits_more() -> None:
    low = quiet("healthy", 2)
    high = VirtualKnee(replace(low.params, current_ma=100.0), 2)
    for knee in (low, high):
        knee.set_pw(150.0)
        knee.advance(3.0)
    assert high.true_angle_deg > low.true_angle_deg + 3.0
    with pytest.raises(ValueError, match="current"):
        VirtualKnee.from_preset("healthy", 2, current_ma=0.0)


def test_set_current_between_runs_equals_a_knee_created_at_that_current() -> None:
    base = quiet("healthy", 2)
    created = VirtualKnee(replace(base.params, current_ma=100.0), 2)
    changed = VirtualKnee(base.params, 2)
    changed.set_current_ma(100.0)
    for knee in (created, changed):
        knee.set_pw(150.0)
        knee.advance(3.0)
    assert changed.params.current_ma == 100.0
    assert changed.true_angle_deg == created.true_angle_deg
    # back to the calibration current: the same PW extends the knee less
    changed.set_current_ma(base.params.calibration_current_ma)
    changed.advance(3.0)
    assert changed.true_angle_deg < created.true_angle_deg - 3.0
    for bad in (0.0, -5.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="current_ma"):
            changed.set_current_ma(bad)
    assert changed.params.current_ma == base.params.calibration_current_ma


def test_next_session_recovers_and_varies() -> None:
    knee = VirtualKnee.from_preset("healthy", 4)
    twin = VirtualKnee.from_preset("healthy", 4)
    day0 = knee.params
    knee.set_pw(250.0)
    knee.advance(30.0)
    assert knee.fatigue < 1.0
    knee.next_session()
    twin.next_session()
    assert knee.fatigue == 1.0 and knee.true_angle_deg == 0.0 and knee.pw_us == 0.0
    assert knee.session_index == 1
    assert knee.params == twin.params  # the day-to-day variation is seeded
    assert knee.params.max_torque_nm != day0.max_torque_nm
    assert knee.params.pw_threshold_us != day0.pw_threshold_us
    with pytest.raises(ValueError):
        knee.next_session(days=0.0)


def test_bad_durations_rejected() -> None:
    knee = VirtualKnee.from_preset("healthy", 0)
    with pytest.raises(ValueError):
        knee.advance(-0.1)
    with pytest.raises(ValueError):
        knee.rest(float("nan"))
