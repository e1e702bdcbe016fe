"""Run programs (SPEC section 2): identification schedule, rho search, executor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmes.control import RiseController
from nmes.plant import VirtualKnee
from nmes.protocols import (
    ControlledRun,
    IdentificationRun,
    RhoSearch,
    StepTest,
    angle_reached_deg,
    execute,
    n_samples,
    run_rho_tests,
)
from nmes.references import sine_deg


@pytest.mark.parametrize(("condition", "duration_s"), [("healthy", 60.0), ("sci", 40.0)])
def test_identification_schedule(condition: str, duration_s: float) -> None:
    for seed in range(20):
        run = IdentificationRun(150.0, 210.0, condition, seed)
        assert run.ts_s == 0.02 and run.duration_s == duration_s
        assert run.schedule_us.size == n_samples(run) == round(duration_s / 0.02)
        assert np.all((run.schedule_us >= 150.0) & (run.schedule_us <= 210.0))
        holds = [lv.hold_s for lv in run.levels]
        assert all(4.0 - 1e-9 <= h <= 7.0 + 1e-9 for h in holds)
        assert sum(holds) == pytest.approx(duration_s)
        starts = [lv.start_s for lv in run.levels]
        assert starts[0] == 0.0
        assert np.allclose(np.diff(starts), holds[:-1])
        for lv in run.levels:
            assert run.tick(lv.start_s + 0.5 * lv.hold_s, 0.0) == lv.pw_us
            assert run.tick(lv.start_s, 0.0) == lv.pw_us
        assert run.reference_deg(3.0) == 0.0


def test_identification_is_seeded() -> None:
    a = IdentificationRun(150.0, 210.0, "healthy", 3)
    b = IdentificationRun(150.0, 210.0, "healthy", 3)
    c = IdentificationRun(150.0, 210.0, "healthy", 4)
    assert a.levels == b.levels
    assert a.levels != c.levels


def test_identification_levels_spread_over_the_band() -> None:
    levels = [lv.pw_us for s in range(30) for lv in IdentificationRun(100, 200, "sci", s).levels]
    assert min(levels) < 115 and max(levels) > 185


def test_identification_rejects_bad_bands() -> None:
    with pytest.raises(ValueError, match="below"):
        IdentificationRun(200.0, 150.0, "healthy", 0)
    with pytest.raises(ValueError, match="rho_max_us"):
        IdentificationRun(200.0, 450.0, "healthy", 0)
    with pytest.raises(ValueError, match="condition"):
        IdentificationRun(100.0, 150.0, "stroke", 0)


def monotone_response(pw_us: float) -> float:
    """A known static map: threshold 100 us, 10 deg at 120 us, 40 deg at 200 us."""
    if pw_us <= 100.0:
        return 0.0
    x = pw_us - 100.0
    return 10.0 * x / 20.0 if x <= 20.0 else 10.0 + 30.0 * (x - 20.0) / 80.0


def run_search(search: RhoSearch, response: object) -> RhoSearch:
    while (pw := search.next_pw_us()) is not None:
        search.record(pw, response(pw))  # type: ignore[operator]
    return search


def test_rho_search_finds_known_rho() -> None:
    search = run_search(RhoSearch("healthy"), monotone_response)
    result = search.result
    assert len(result.points) <= search.max_steps
    assert abs(monotone_response(result.rho_min_us) - 10.0) <= 1.0
    assert abs(monotone_response(result.rho_max_us) - 40.0) <= 1.0
    assert result.rho_min_us == pytest.approx(120.0, abs=2.0)
    assert result.rho_max_us == pytest.approx(200.0, abs=3.0)
    assert not result.near_limit
    pws = [p for p, _ in result.points]
    assert pws[:3] == sorted(pws[:3])  # the ramp goes up


def test_rho_search_with_a_strong_leg_steps_down() -> None:
    search = run_search(RhoSearch("healthy", start_us=200.0),
                        lambda pw: monotone_response(pw + 60.0))
    result = search.result
    assert abs(monotone_response(result.rho_min_us + 60.0) - 10.0) <= 1.0
    assert abs(monotone_response(result.rho_max_us + 60.0) - 40.0) <= 1.0


def test_rho_search_weak_leg_advises_more_current() -> None:
    search = run_search(RhoSearch("sci"), lambda pw: monotone_response(pw / 2.5))
    result = search.result
    assert len(result.points) <= search.max_steps
    assert result.near_limit
    assert "raise the current" in result.advice
    assert result.rho_max_us == 400.0


def test_rho_search_respects_budget_on_noisy_response() -> None:
    rng = np.random.default_rng(0)
    search = RhoSearch("sci", max_steps=8)
    run_search(search, lambda pw: monotone_response(pw - 80.0) + float(rng.normal(0, 2.0)))
    assert len(search.points) <= 8
    assert search.done


def test_step_test_executes_constant_pw() -> None:
    knee = VirtualKnee.from_preset("healthy", 1)
    rec = execute(StepTest(200.0), knee)
    assert len(rec) == 200 and rec.ts_s == pytest.approx(0.02)
    assert np.all(rec.pw_us == 200.0) and np.all(rec.ref_deg == 0.0)
    assert knee.pw_us == 0.0  # stimulation off after the run
    assert angle_reached_deg(rec) == pytest.approx(np.mean(rec.angle_deg[-50:]))
    assert angle_reached_deg(rec) > 5.0


@pytest.mark.slow
def test_rho_tests_on_the_virtual_knee() -> None:
    knee = VirtualKnee.from_preset("healthy", 8)
    result, recordings = run_rho_tests(knee, "healthy")
    assert len(recordings) == len(result.points) <= 14
    assert result.rho_min_us < result.rho_max_us
    knee.rest(120.0)
    assert angle_reached_deg(execute(StepTest(result.rho_min_us), knee)) == pytest.approx(
        10.0, abs=1.5)
    knee.rest(120.0)
    assert angle_reached_deg(execute(StepTest(result.rho_max_us), knee)) == pytest.approx(
        40.0, abs=1.5)


def test_controlled_run_uses_references_and_converts_to_rad() -> None:
    ctrl = RiseController(3.07, 4.37, 21.73, 1.56, pw0_us=150.0, pw_upper_us=250.0)
    run = ControlledRun(ctrl, "sine", "healthy")
    assert run.kind == "controlled" and run.ts_s == 0.005 and run.duration_s == 60.0
    assert run.reference_deg(2.5) == pytest.approx(float(sine_deg(2.5)))
    assert run.reference_deg(2.5001) == pytest.approx(float(sine_deg(2.5001)))
    twin = RiseController(3.07, 4.37, 21.73, 1.56, pw0_us=150.0, pw_upper_us=250.0)
    for k, angle in enumerate([0.0, 1.0, 3.0, 2.0]):
        t = k * 0.005
        assert run.tick(t, angle) == twin.step(math.radians(float(sine_deg(t))),
                                               math.radians(angle))
    assert ControlledRun(ctrl, "step", "sci").duration_s == 30.0
    assert ControlledRun(ctrl, "step", "sci").reference_deg(1.0) == 30.0
    with pytest.raises(ValueError, match="reference"):
        ControlledRun(ctrl, "ramp", "sci")


@pytest.mark.slow
def test_controlled_run_tracks_on_the_virtual_knee() -> None:
    knee = VirtualKnee.from_preset("healthy", 2)
    result, _ = run_rho_tests(knee, "healthy")
    knee.rest(180.0)
    ctrl = RiseController(3.07, 4.37, 21.73, 1.56, pw0_us=result.rho_min_us,
                          pw_upper_us=min(result.rho_max_us * 1.2 + 20.0, 400.0))
    rec = execute(ControlledRun(ctrl, "sine", "healthy", duration_s=20.0), knee)
    assert len(rec) == 4000
    assert rec.pw_us[0] == result.rho_min_us
    assert np.all(rec.pw_us <= ctrl.pw_upper_us)
    late = rec.t_s >= 5.0
    assert np.sqrt(np.mean((rec.ref_deg[late] - rec.angle_deg[late]) ** 2)) < 5.0
