"""One test per safety rule (SPEC s. 8), on the simulated clock and the simulated knee.

Each test provokes the cause at a known time and checks that the PW is 0 from the tick that
sees it on (one control tick, 5 ms, at most after the cause) and that the cause is recorded.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from bridge.clock import SimulatedClock
from bridge.plan import RunPlan
from bridge.realtime import KernelProbe
from bridge.runner import STALL_PHASES, RunEnd, Stall
from bridge.safety import (
    GuardedStimulator,
    LinkMonitor,
    PlanRefusedError,
    SafetyConfig,
    SafetyError,
    StopCause,
)
from bridge.service import finish_report
from nmes.metrics import LOSS_DURATION_S, tec_s
from tests.bridge.rig import FaultyGoniometer, Rig, SlowGoniometer, controlled_plan

TS = 0.005


def assert_stopped(rig: Rig, outcome: object, cause: StopCause, cause_t_s: float) -> None:
    """Stopped for ``cause`` within one tick of ``cause_t_s``; no PW > 0 from then on."""
    assert outcome.status == "stopped"  # type: ignore[attr-defined]
    assert outcome.stop_cause == cause.value  # type: ignore[attr-defined]
    stop_t = outcome.stop_t_s  # type: ignore[attr-defined]
    assert cause_t_s - 1e-9 <= stop_t <= cause_t_s + TS + 1e-9
    assert all(pw == 0.0 for pw in rig.pw_commands_from(stop_t))
    assert rig.last_positive_pw_time() < stop_t
    assert rig.sim.knee.pw_us == 0.0 and rig.sim.stop_count >= 1
    # the data recorded before the stop are kept
    t = rig.samples()["t_s"]
    assert t and t[-1] <= stop_t + 1e-9 and len(t) >= round(stop_t / TS)


def test_pw_is_clamped_to_the_upper_bound(rig: Rig) -> None:
    # a step to 40 deg with a low bound saturates the controller at the bound all along
    outcome, _ = rig.run(controlled_plan(reference="step", pw_upper_us=150.0, pw0_us=140.0))
    assert outcome.status == "completed"
    pw = rig.samples()["pw_us"]
    assert max(pw) == 150.0 and min(pw) >= 0.0
    assert all(0.0 <= c <= 150.0 for _, c in rig.sim.commands or [])


def test_guarded_stimulator_clamps_and_zeroes_bad_values(rig: Rig) -> None:
    stim = GuardedStimulator(rig.sim)
    assert stim.set_pw_us(100.0) == 0.0  # not armed: nothing is delivered
    stim.arm(pw_upper_us=200.7, current_ma=80.0, frequency_hz=25.0)
    assert [stim.set_pw_us(v) for v in (1e6, -5.0, math.nan, 120.0)] == [200.0, 0, 0, 120.0]


@pytest.mark.parametrize("pw_upper", [400.5, 1000.0, 0.0, math.inf])
def test_plan_above_the_stimulator_limit_is_refused(pw_upper: float) -> None:
    with pytest.raises(PlanRefusedError, match="pw_upper_us"):
        RunPlan.from_json(controlled_plan(pw_upper_us=pw_upper))


def test_pw0_above_the_upper_bound_is_refused() -> None:
    with pytest.raises(PlanRefusedError, match="pw0_us"):
        RunPlan.from_json(controlled_plan(pw0_us=260.0, pw_upper_us=250.0))


def test_unconfirmed_plan_is_refused() -> None:
    with pytest.raises(PlanRefusedError, match="confirmed"):
        RunPlan.from_json(controlled_plan(confirmed=False))
    assert RunPlan.from_json(controlled_plan(confirmed=True)).run_id == 1


def test_plan_the_science_core_rejects_is_refused_not_crashed() -> None:
    # an identification run shorter than one 4 s PW level: refused with the core's reason
    plan = controlled_plan(kind="identification", reference=None, gains=None, ts_s=0.02,
                           rho_min_us=120.0, rho_max_us=200.0, seed=3, duration_s=2.0)
    with pytest.raises(PlanRefusedError, match="invalid plan"):
        RunPlan.from_json(plan)
    with pytest.raises(PlanRefusedError, match="alpha1"):
        RunPlan.from_json(controlled_plan(gains={"alpha1": -1.0, "alpha2": 2.0, "ks": 30.0,
                                                 "beta": 5.0}))


@pytest.mark.parametrize("field_name, value", [("current_ma", 200.0), ("frequency_hz", 0.0)])
def test_plan_with_unsafe_current_or_frequency_is_refused(field_name: str, value: float) -> None:
    with pytest.raises(PlanRefusedError, match=field_name):
        RunPlan.from_json(controlled_plan(**{field_name: value}))


def test_current_and_frequency_are_fixed_during_a_run(rig: Rig) -> None:
    refused: list[str] = []

    def try_change(t_s: float, ref: float, angle: float, pw: float) -> None:
        assert rig.runner is not None
        if abs(t_s - 1.0) < 1e-9:
            for change in (rig.runner.stimulator.set_current_ma,
                           rig.runner.stimulator.set_frequency_hz):
                try:
                    change(50.0)
                except SafetyError as exc:
                    refused.append(str(exc))

    outcome, _ = rig.run(controlled_plan(duration_s=2.0, current_ma=90.0), on_sample=try_change)
    assert len(refused) == 2 and outcome.status == "completed"
    assert rig.sim.current_ma == 90.0 and rig.sim.frequency_hz == 25.0
    assert rig.sim.knee.params.current_ma == 90.0  # the virtual knee stimulated at 90 mA


def test_patient_button(rig: Rig) -> None:
    def press(t_s: float, *_: float) -> None:
        if t_s >= 2.0:
            rig.button.press()

    outcome, _ = rig.run(controlled_plan(), on_sample=press)
    assert_stopped(rig, outcome, StopCause.PATIENT_BUTTON, 2.0)


def test_browser_stop(rig: Rig) -> None:
    # the command poller calls signal.request from its thread; here the hook does, at t = 3 s
    def browser(t_s: float, *_: float) -> None:
        if t_s >= 3.0:
            rig.signal.request(StopCause.BROWSER_STOP)

    outcome, _ = rig.run(controlled_plan(), on_sample=browser)
    assert_stopped(rig, outcome, StopCause.BROWSER_STOP, 3.0)
    assert outcome.stop_latency_s is not None and outcome.stop_latency_s >= 0


@pytest.mark.parametrize("missing", [None, math.nan, math.inf])
def test_angle_missing(rig: Rig, missing: float | None) -> None:
    rig.goniometer = FaultyGoniometer(rig.sim, rig.clock, 1.5, lambda _a: missing)
    outcome, _ = rig.run(controlled_plan())
    assert_stopped(rig, outcome, StopCause.ANGLE_MISSING, 1.5)


def test_angle_frozen(rig: Rig) -> None:
    config = SafetyConfig(link_lost_s=None, frozen_s=0.5)
    rig.goniometer = FaultyGoniometer(rig.sim, rig.clock, 1.5, lambda _a: 12.5)
    outcome, _ = rig.run(controlled_plan(), config=config)
    assert_stopped(rig, outcome, StopCause.ANGLE_FROZEN, 1.5 + 0.5)


def test_a_noisy_angle_is_not_frozen(rig: Rig) -> None:
    outcome, _ = rig.run(controlled_plan(duration_s=3.0),
                         config=SafetyConfig(link_lost_s=None, frozen_s=0.05))
    assert outcome.status == "completed"


@pytest.mark.parametrize("offset_deg", [120.0, -80.0])
def test_angle_out_of_range(rig: Rig, offset_deg: float) -> None:
    rig.goniometer = FaultyGoniometer(rig.sim, rig.clock, 2.5, lambda a: a + offset_deg)
    outcome, _ = rig.run(controlled_plan())
    assert_stopped(rig, outcome, StopCause.ANGLE_OUT_OF_RANGE, 2.5)


def test_safe_range_is_configurable(rig: Rig) -> None:
    config = SafetyConfig(link_lost_s=None, safe_angle_min_deg=-5.0, safe_angle_max_deg=20.0)
    outcome, _ = rig.run(controlled_plan(), config=config)  # the sine goes up to 40 deg
    assert outcome.stop_cause == "angle_out_of_range"
    angles, pw = rig.samples()["angle_deg"], rig.samples()["pw_us"]
    # the reading that stopped the run is kept (with PW 0), every earlier one was in range
    assert max(angles[:-1]) <= 20.0 < angles[-1] and pw[-1] == 0.0


def test_a_pw_held_longer_than_the_hold_limit_stops(rig: Rig) -> None:
    # the loop stalls 150 ms after the tick at t = 1 s: the PW of that tick stood 150 ms
    def stall(t_s: float, *_: float) -> None:
        if abs(t_s - 1.0) < 1e-9:
            rig.clock.advance(0.15)

    outcome, _ = rig.run(controlled_plan(), config=SafetyConfig(link_lost_s=None),
                         on_sample=stall)
    assert outcome.stop_cause == "deadline_missed"
    # the first tick after the stall stops: its sample is the last, with PW 0
    samples = rig.samples()
    assert outcome.stop_t_s == samples["t_s"][-1] and samples["pw_us"][-1] == 0.0
    # the stop's sample keeps the reference of its instant (the sine never drops to 0)
    assert samples["ref_deg"][-1] > 5.0 and abs(samples["ref_deg"][-1] - samples["ref_deg"][-2]) < 2
    assert 1.0 + 0.15 - TS <= outcome.stop_t_s <= 1.0 + 0.15 + TS + 1e-9  # type: ignore[operator]
    assert rig.sim.commands is not None
    assert [pw for _, pw in rig.sim.commands[-2:]] == [0.0, 0.0] and rig.sim.knee.pw_us == 0.0


def test_a_pw_held_just_under_the_limit_does_not_stop(rig: Rig) -> None:
    def stall(t_s: float, *_: float) -> None:
        if round(t_s / TS) % 100 == 0 and t_s > 0:  # 90 ms stalls every 0.5 s
            rig.clock.advance(0.09)

    outcome, _ = rig.run(controlled_plan(duration_s=4.0), config=SafetyConfig(link_lost_s=None),
                         on_sample=stall)
    assert outcome.status == "completed" and outcome.timing.missed_deadlines > 100


class OversleepingClock(SimulatedClock):
    """A simulated clock whose first sleep to a deadline at or after ``from_s`` returns
    ``late_s`` late (a thread the kernel, the hypervisor or the GIL kept waiting)."""

    def __init__(self, from_s: float, late_s: float) -> None:
        super().__init__()
        self.from_s, self.late_s, self.overslept = from_s, late_s, False

    def sleep_until(self, deadline_s: float) -> None:
        super().sleep_until(deadline_s)
        if not self.overslept and deadline_s >= self.from_s - 1e-9:
            self.overslept = True
            self.advance(self.late_s)


def assert_held_too_long(outcome: RunEnd, phase: str, phase_ms: float) -> Stall:
    """A deadline_missed stop whose account adds up and blames ``phase`` for ``phase_ms``."""
    assert outcome.stop_cause == "deadline_missed" and outcome.stall is not None
    stall = outcome.stall
    phases = [getattr(stall, f"{name}_ms") for name in STALL_PHASES]
    assert stall.held_ms > stall.limit_ms == 100.0
    assert sum(phases) == pytest.approx(stall.held_ms, abs=0.01)
    assert stall.phase == phase and getattr(stall, f"{phase}_ms") == pytest.approx(phase_ms)
    # the report and the log line carry it
    assert finish_report(outcome, 1)["timing"]["stall"] == stall.report()
    assert f"mostly in {phase}" in stall.describe()
    if KernelProbe().available:  # Linux: the kernel's counters around the stall come along
        assert stall.window_ms is not None and stall.steal_ms is not None
        assert "stolen by the hypervisor" in stall.describe()
    return stall


def test_a_slow_goniometer_read_is_named_as_the_stall(rig: Rig) -> None:
    rig.goniometer = SlowGoniometer(rig.sim, rig.clock, 1.0, 0.15)
    outcome, _ = rig.run(controlled_plan(), config=SafetyConfig(link_lost_s=None))
    stall = assert_held_too_long(outcome, "read", 150.0)
    # PW at 0.995 s, asleep to 1.0 s, woke on time, then the read took 150 ms
    assert stall.held_ms == pytest.approx(155.0) and stall.sleep_ms == pytest.approx(5.0)
    assert stall.wake_late_ms == 0.0 and stall.hook_ms == 0.0


def test_a_slow_hook_is_named_as_the_stall(rig: Rig) -> None:
    def stall_hook(t_s: float, *_: float) -> None:
        if abs(t_s - 1.0) < 1e-9:
            rig.clock.advance(0.15)

    outcome, _ = rig.run(controlled_plan(), config=SafetyConfig(link_lost_s=None),
                         on_sample=stall_hook)
    stall = assert_held_too_long(outcome, "hook", 150.0)
    # the next tick took the slot the hook ended in: no sleep, no late wake-up, a fast read
    assert stall.held_ms == pytest.approx(150.0) and stall.sleep_ms == 0.0
    assert stall.wake_late_ms == 0.0 and stall.read_ms == 0.0


def test_a_late_wake_up_is_named_as_the_stall(tmp_path: Path) -> None:
    rig = Rig(tmp_path, clock=OversleepingClock(1.0, 0.15))
    outcome, _ = rig.run(controlled_plan(), config=SafetyConfig(link_lost_s=None))
    stall = assert_held_too_long(outcome, "wake_up", 150.0)
    assert stall.wake_late_ms == pytest.approx(150.0) and stall.read_ms == 0.0
    assert outcome.timing.missed_deadlines == 0  # the stall is in no tick's statistics


def test_a_stop_for_another_cause_has_no_stall_account(rig: Rig) -> None:
    rig.goniometer = FaultyGoniometer(rig.sim, rig.clock, 1.0, lambda _: None)
    outcome, _ = rig.run(controlled_plan(), config=SafetyConfig(link_lost_s=None))
    assert outcome.stop_cause == "angle_missing" and outcome.stall is None
    assert "stall" not in finish_report(outcome, 1)["timing"]


def test_jitter_on_every_tick_endangers_nobody_and_stops_nothing(rig: Rig) -> None:
    # from t = 1 s every goniometer read takes 7 ms: each 5 ms tick overruns its deadline
    # (the old rule stopped after 5 misses); the PW is still updated every 7 ms
    rig.goniometer = SlowGoniometer(rig.sim, rig.clock, 1.0, 0.007)
    outcome, _ = rig.run(controlled_plan(duration_s=4.0), config=SafetyConfig(link_lost_s=None))
    assert outcome.status == "completed" and outcome.timing.missed_deadlines > 200


class AgedGoniometer:
    """A goniometer that reports the age of its reading: 80 ms old from ``from_s`` on."""

    def __init__(self, rig: Rig, from_s: float) -> None:
        self.rig, self.from_s = rig, from_s

    def read_angle_deg(self) -> float | None:
        return self.rig.sim.read_angle_deg()

    def reading_age_s(self) -> float:
        return 0.08 if self.rig.clock.now() >= self.from_s - 1e-9 else 0.002


def test_an_angle_older_than_the_age_limit_stops(rig: Rig) -> None:
    rig.goniometer = AgedGoniometer(rig, 1.0)  # type: ignore[assignment]
    outcome, _ = rig.run(controlled_plan(), config=SafetyConfig(link_lost_s=None))
    assert_stopped(rig, outcome, StopCause.ANGLE_MISSING, 1.0)


@pytest.mark.parametrize("field", ["max_pw_hold_s", "max_angle_age_s"])
@pytest.mark.parametrize("value", [0.0, 0.3, -1.0])
def test_the_timing_limits_stay_within_the_activation_time_constant(field: str,
                                                                     value: float) -> None:
    with pytest.raises(ValueError, match="activation time constant"):
        SafetyConfig(**{field: value})  # type: ignore[arg-type]


def test_link_lost(rig: Rig) -> None:
    config = SafetyConfig(link_lost_s=1.5)
    link = LinkMonitor(rig.clock.now)

    def contact(t_s: float, *_: float) -> None:
        if t_s < 2.0 and round(t_s / TS) % 40 == 0:  # an ack every 0.2 s, until t = 2 s
            link.touch()

    outcome, _ = rig.run(controlled_plan(), config=config, link=link, on_sample=contact)
    last_contact = 1.8
    assert_stopped(rig, outcome, StopCause.LINK_LOST, last_contact + 1.5)


def test_controlled_run_never_lasts_longer_than_planned(rig: Rig) -> None:
    outcome, _ = rig.run(controlled_plan(duration_s=2.0))
    t = rig.samples()["t_s"]
    assert outcome.status == "completed" and outcome.n_samples == len(t) == 400
    assert t[-1] < 2.0 and rig.last_positive_pw_time() < 2.0 and rig.sim.knee.pw_us == 0.0


def test_rho_search_is_cut_at_the_planned_duration(rig: Rig) -> None:
    plan = controlled_plan(kind="rho_test", mode="auto", reference=None, gains=None,
                           pw0_us=None, ts_s=0.02, duration_s=9.0, rest_s=2.0,
                           pw_upper_us=400.0)
    outcome, _ = rig.run(plan)
    assert outcome.stop_cause == "duration_limit" and outcome.stop_t_s == pytest.approx(9.0)
    assert rig.samples()["t_s"][-1] < 9.0 and rig.last_positive_pw_time() < 9.0
    # step 1 (0-4 s), rest (4-6 s), step 2 cut at 9 s: only the complete step is a result
    samples = rig.samples()
    assert any(pw > 0 for t, pw in zip(samples["t_s"], samples["pw_us"], strict=True) if t > 6)
    assert outcome.rho_result is not None and len(outcome.rho_result["steps"]) == 1
    assert outcome.rho_result["advise_raise_current"] is False


def test_a_rho_step_with_late_ticks_still_ends_on_time(rig: Rig) -> None:
    # reads of 45 ms from 1 s on make the 20 ms loop skip samples: the step ends by its clock
    rig.goniometer = SlowGoniometer(rig.sim, rig.clock, 1.0, 0.045)
    plan = controlled_plan(kind="rho_test", mode="single", pw_us=200.0, reference=None,
                           gains=None, pw0_us=None, ts_s=0.02, duration_s=4.0,
                           pw_upper_us=400.0)
    outcome, _ = rig.run(plan, config=SafetyConfig(link_lost_s=None))
    assert outcome.timing.missed_deadlines > 0 and outcome.n_samples < 200
    assert (outcome.status, outcome.stop_cause, outcome.stop_t_s) == ("completed", None, None)
    assert outcome.rho_result is not None and len(outcome.rho_result["steps"]) == 1


def test_tracking_lost_ends_the_run_after_5_s(rig: Rig) -> None:
    # from t = 4 s at the latest (the sensor then reads 40 deg low, the bound keeps the leg
    # below ~40 deg) the error stays outside the band; the run must end exactly where the
    # offline TEC rule of nmes.metrics says tracking was lost, plus 5 s
    config = SafetyConfig(link_lost_s=None, stop_on_tracking_loss=True, safe_angle_min_deg=-60)
    rig.goniometer = FaultyGoniometer(rig.sim, rig.clock, 4.0, lambda a: a - 40.0)
    outcome, _ = rig.run(controlled_plan(duration_s=20.0, pw_upper_us=150.0), config=config)
    samples = rig.samples()
    errors = [abs(r - a) for r, a in zip(samples["ref_deg"], samples["angle_deg"], strict=True)]
    assert min(errors[:800]) <= 5.0  # the leg tracked before the fault
    tec = tec_s(samples["t_s"], samples["ref_deg"], samples["angle_deg"])
    assert tec is not None and tec <= 4.0
    assert_stopped(rig, outcome, StopCause.TRACKING_LOST, tec + LOSS_DURATION_S - TS)


def test_tracking_rule_is_off_by_default(rig: Rig) -> None:
    config = SafetyConfig(link_lost_s=None, safe_angle_min_deg=-60)
    rig.goniometer = FaultyGoniometer(rig.sim, rig.clock, 4.0, lambda a: a - 40.0)
    outcome, _ = rig.run(controlled_plan(duration_s=12.0, pw_upper_us=150.0), config=config)
    assert outcome.status == "completed"
