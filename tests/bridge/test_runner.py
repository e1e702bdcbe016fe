"""The runner executes the core's run programs: same samples as the offline executor."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.runner import TimingStats
from nmes.control import RiseController
from nmes.plant import VirtualKnee
from nmes.protocols import (
    ControlledRun,
    IdentificationRun,
    StepTest,
    angle_reached_deg,
    execute,
)
from tests.bridge.rig import Rig, controlled_plan


def open_loop_plan(**overrides: object) -> dict[str, object]:
    return controlled_plan(reference=None, gains=None, pw0_us=None, ts_s=0.02, **overrides)


def test_controlled_run_matches_the_offline_executor(rig: Rig) -> None:
    outcome, _ = rig.run(controlled_plan(duration_s=10.0))
    offline = execute(ControlledRun(RiseController(1.0, 2.0, 30.0, 5.0, pw0_us=120.0,
                                                   pw_upper_us=250.0), "sine", "healthy", 10.0),
                      VirtualKnee.from_preset("healthy", rig.seed))
    s = rig.samples()
    assert outcome.status == "completed" and outcome.timing.n_ticks == 2000
    np.testing.assert_array_equal(s["pw_us"], offline.pw_us)
    np.testing.assert_array_equal(s["angle_deg"], offline.angle_deg)
    np.testing.assert_allclose(s["ref_deg"], offline.ref_deg)
    u = [x for c in rig.journal.chunks_of(1) for x in c["extra"]["u_us"]]
    assert len(u) == 2000 and any(x != 0 for x in u)


def test_identification_run_matches_the_offline_executor(rig: Rig) -> None:
    plan = open_loop_plan(kind="identification", rho_min_us=120.0, rho_max_us=200.0, seed=11,
                          duration_s=20.0)
    outcome, _ = rig.run(plan)
    offline = execute(IdentificationRun(120.0, 200.0, "healthy", 11, duration_s=20.0),
                      VirtualKnee.from_preset("healthy", rig.seed))
    s = rig.samples()
    assert outcome.status == "completed" and len(s["t_s"]) == 1000  # 50 Hz
    np.testing.assert_array_equal(s["pw_us"], offline.pw_us)
    np.testing.assert_array_equal(s["angle_deg"], offline.angle_deg)


def test_single_rho_step_reports_the_angle_reached(rig: Rig) -> None:
    outcome, _ = rig.run(open_loop_plan(kind="rho_test", mode="single", pw_us=160.0,
                                        duration_s=4.0))
    offline = execute(StepTest(160.0), VirtualKnee.from_preset("healthy", rig.seed))
    assert outcome.status == "completed" and outcome.rho_result is not None
    (step,) = outcome.rho_result["steps"]
    assert step["pw_us"] == 160.0
    assert step["angle_deg"] == pytest.approx(angle_reached_deg(offline))


def test_auto_rho_search_rests_in_run_time_between_steps(rig: Rig) -> None:
    plan = open_loop_plan(kind="rho_test", mode="auto", duration_s=400.0, rest_s=5.0,
                          pw_upper_us=400.0)
    outcome, _ = rig.run(plan)
    result = outcome.rho_result
    assert outcome.status == "completed" and result is not None
    assert len(result["steps"]) >= 3 and result["rho_min_us"] is not None
    assert result["rho_max_us"] is not None and result["rho_min_us"] < result["rho_max_us"]
    step = [x for c in rig.journal.chunks_of(1) for x in c["extra"]["step"]]
    pw = rig.samples()["pw_us"]
    assert all(p == 0.0 for p, k in zip(pw, step, strict=True) if k == 0)  # rest: no stimulation
    n_step = sum(1 for k in step if k == 1)
    assert n_step == 200  # 4 s at 50 Hz
    first_rest = step.index(2) - step.index(0, 200)
    assert first_rest == 250  # 5 s of rest at 50 Hz, taken in run time


def test_a_rho_step_above_the_upper_bound_is_never_delivered(rig: Rig) -> None:
    plan = open_loop_plan(kind="rho_test", mode="auto", duration_s=400.0, rest_s=1.0,
                          pw_upper_us=100.0)
    outcome, _ = rig.run(plan)
    assert outcome.status == "completed" and outcome.rho_result is not None
    assert max(rig.samples()["pw_us"]) <= 100.0
    assert outcome.rho_result["rho_max_us"] is None  # theta_max out of reach under the bound


def test_a_failing_driver_stops_the_run_with_pw_zero(rig: Rig) -> None:
    class BrokenGoniometer:
        def read_angle_deg(self) -> float:
            if rig.clock.now() >= 1.0:
                raise OSError("serial port closed")
            return rig.sim.read_angle_deg()

    rig.goniometer = BrokenGoniometer()
    outcome, _ = rig.run(controlled_plan())
    assert outcome.stop_cause == "bridge_error" and outcome.stop_t_s == pytest.approx(1.0)
    assert rig.sim.knee.pw_us == 0.0


def test_timing_statistics() -> None:
    stats = TimingStats.from_samples([0.001] * 99 + [0.004], [0.0] * 50 + [0.002] * 50, 3)
    assert stats.n_ticks == 100 and stats.missed_deadlines == 3
    assert stats.tick_p50_ms == pytest.approx(1.0) and 1.0 < stats.tick_p99_ms < 4.0
    assert stats.tick_max_ms == pytest.approx(4.0) and stats.jitter_ms == pytest.approx(2.0)
    assert set(stats.report()) == {"tick_p50_ms", "tick_p99_ms", "jitter_ms", "missed_deadlines"}
