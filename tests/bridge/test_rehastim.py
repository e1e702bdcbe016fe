"""The RehaStim2 adapter against an emulated RehaStim2 on a pseudo-terminal (ScienceMode2)."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.devices import sciencemode2 as sm2
from bridge.devices.rehastim import EmergencySwitch, RehaStim2Stimulator, StimulatorError
from tests.bridge.emulators import (
    GET_MODE,
    LOSE_ALL,
    RUNNING,
    START_CLM,
    START_MODE,
    STOP_CLM,
    RehaStim2Emulator,
    crc8_bitwise,
)
from tests.support import REPO_ROOT
from tests.support.processes import Processes

pytest.importorskip("serial")


def wait_for(condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Poll ``condition`` until it holds (the machine is shared: generous, never asserted)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


@pytest.fixture
def emulator() -> Iterator[RehaStim2Emulator]:
    emu = RehaStim2Emulator()
    yield emu
    emu.close()


@pytest.fixture
def stim(emulator: RehaStim2Emulator) -> Iterator[RehaStim2Stimulator]:
    s = RehaStim2Stimulator(emulator.port, max_pw_us=400.0, max_current_ma=100.0)
    yield s
    s.close()


def arm(stim: RehaStim2Stimulator, current_ma: float = 80.0, frequency_hz: float = 25.0) -> None:
    """What GuardedStimulator.arm does: PW 0, current, frequency."""
    stim.set_pw_us(0.0)
    stim.set_current_ma(current_ma)
    stim.set_frequency_hz(frequency_hz)


# ------------------------------------------------------------------------------- framing
@given(st.binary(max_size=60))
def test_crc8_matches_the_bitwise_definition(data: bytes) -> None:
    assert sm2.crc8(data) == crc8_bitwise(data)


@given(st.integers(0, 255), st.integers(0, 255), st.binary(max_size=30))
def test_frames_round_trip_and_carry_no_raw_control_byte(number: int, command: int,
                                                        params: bytes) -> None:
    frame = sm2.encode(number, command, params)
    assert frame[0] == sm2.START_BYTE and frame[-1] == sm2.STOP_BYTE
    data = frame[5:-1]
    assert sm2.START_BYTE not in data and sm2.STOP_BYTE not in data
    assert sm2.decode(frame) == sm2.Packet(number, command, params)
    reader = sm2.FrameReader()
    assert reader.feed(b"\x00\x0f" + frame[:4]) == [] and reader.feed(frame[4:]) == [frame]


def test_a_header_whose_stuffed_checksum_is_a_delimiter_still_frames() -> None:
    # find frames whose CRC XOR 0x55 is the stop byte and the start byte
    found: dict[int, bytes] = {}
    for pw in range(501):
        frame = sm2.encode(3, sm2.Command.START_CHANNEL_LIST_MODE,
                           sm2.start_channel_list_params([(pw, 80)]))
        if frame[2] in (sm2.STOP_BYTE, sm2.START_BYTE):
            found.setdefault(frame[2], frame)
    assert set(found) == {sm2.STOP_BYTE, sm2.START_BYTE}
    reader = sm2.FrameReader()
    assert reader.feed(b"".join(found.values())) == list(found.values())


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda f: f[:-1] + b"\x00", "0xF0 to 0x0F"),
    (lambda f: f[:2] + bytes((f[2] ^ 1,)) + f[3:], "checksum"),
    (lambda f: f[:4] + bytes((f[4] ^ 1,)) + f[5:], "length"),
    (lambda f: f[:1] + b"\x00" + f[2:], "stuffing byte"),
])
def test_broken_frames_are_refused(mutate: Callable[[bytes], bytes], message: str) -> None:
    frame = sm2.encode(1, sm2.Command.STOP_CHANNEL_LIST_MODE)
    with pytest.raises(sm2.FrameError, match=message):
        sm2.decode(mutate(frame))


def test_channel_list_parameters_are_encoded_and_checked() -> None:
    p = sm2.init_channel_list_params([1], 25.0)
    assert p == bytes((0, 0b1, 0, 13, 0, 78, 0))  # (40 ms - 1) / 0.5 = 78
    assert sm2.main_interval_coded(125.0) == 14 and sm2.main_interval_coded(1.0) == 1998
    for bad in (200.0, 0.5):
        with pytest.raises(ValueError, match="period"):
            sm2.init_channel_list_params([1], bad)
    assert sm2.start_channel_list_params([(300, 80)]) == bytes((0, 1, 44, 80))
    with pytest.raises(ValueError):
        sm2.start_channel_list_params([(501, 80)])
    with pytest.raises(ValueError):
        sm2.start_channel_list_params([(100, 128)])


# ------------------------------------------------------------------- adapter and device
def test_handshake_init_and_updates_reach_the_device_with_valid_frames(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    assert wait_for(lambda: emulator.connected)  # InitAck echoed the (stuffed) Init number
    arm(stim, current_ma=81.0, frequency_hz=25.0)
    assert emulator.mode != START_MODE and emulator.frequency_hz == pytest.approx(25.0)
    for pw in range(100, 300, 2):  # 100 ticks of a changing PW
        stim.set_pw_us(float(pw))
        time.sleep(0.005)
    assert wait_for(lambda: emulator.pw_us == 298)
    assert emulator.mode == RUNNING and emulator.current_ma == 80  # 2 mA steps, rounded down
    # coalesced: at most one update per stimulation period, the newest value last
    assert 1 <= len(emulator.updates) < 100
    assert emulator.updates[-1].pw_us == 298
    assert wait_for(lambda: stim.device_pw_us == 298)  # acknowledged
    stim.set_pw_us(0.0)
    assert wait_for(lambda: emulator.pw_us == 0)
    stim.stop()
    assert emulator.mode == START_MODE and not emulator.stimulating()
    stim.stop()  # twice: no error, no second command needed
    assert emulator.violations == []


def test_the_adapter_keeps_its_own_hard_limits(emulator: RehaStim2Emulator,
                                               stim: RehaStim2Stimulator) -> None:
    with pytest.raises(ValueError, match="adapter's limit"):
        stim.set_current_ma(110.0)  # above max_current_ma=100
    with pytest.raises(ValueError, match="period"):
        stim.set_frequency_hz(200.0)
    arm(stim)
    stim.set_pw_us(450.0)  # above max_pw_us=400: clamped, never sent
    assert wait_for(lambda: emulator.pw_us == 400)
    assert stim.clamped_pw_count == 1
    stim.set_pw_us(12.0)  # the firmware would deliver 20 us: the adapter sends 0
    assert wait_for(lambda: emulator.pw_us == 0)
    stim.set_pw_us(float("nan"))
    time.sleep(0.1)
    assert emulator.pw_us == 0 and all(u.pw_us in (0, 400) for u in emulator.updates)
    stim.stop()
    assert emulator.violations == []


@pytest.mark.slow
def test_the_watchdog_keeps_stimulation_alive_while_the_bridge_is(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    arm(stim)
    stim.set_pw_us(150.0)
    assert wait_for(emulator.stimulating)
    time.sleep(3 * emulator.watchdog_s)  # a constant PW: only watchdogs keep it alive
    assert emulator.watchdog_expired == 0 and emulator.stimulating()
    assert sm2.Command.WATCHDOG in emulator.commands
    stim.stop()
    assert emulator.violations == []


def test_a_silent_device_never_blocks_the_tick_and_the_error_surfaces(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    arm(stim)
    emulator.answer = False  # cable pulled: no acknowledgement any more
    for pw in range(100, 200):
        stim.set_pw_us(float(pw))  # returns at once: the writer thread waits, not the tick
    with pytest.raises(StimulatorError, match="no acknowledgement"):
        assert wait_for(lambda: stim.error is not None)
        stim.set_pw_us(150.0)
    with pytest.raises(StimulatorError, match="did not confirm the stop") as stopped:
        stim.stop()  # returns within its deadline although the device does not answer
    assert stopped.value.stop_cause == "stimulator_lost"  # it stopped answering
    assert stim.error is not None and not stim.connected  # silent: the watchdog stops it
    stim.stop()  # twice: nothing more to do, no error


def test_a_refused_command_is_an_error_of_the_run(emulator: RehaStim2Emulator,
                                                  stim: RehaStim2Stimulator) -> None:
    arm(stim)
    stim.set_pw_us(100.0)
    assert wait_for(lambda: emulator.pw_us == 100)
    emulator.refuse[sm2.Command.START_CHANNEL_LIST_MODE] = -8  # busy
    stim.set_pw_us(200.0)
    assert wait_for(lambda: stim.error is not None)
    with pytest.raises(StimulatorError, match="StartChannelListMode refused: busy"):
        stim.set_pw_us(200.0)
    stim.stop()
    assert not emulator.stimulating()
    emulator.refuse[sm2.Command.INIT_CHANNEL_LIST_MODE] = -2  # next init: parameter error
    stim.set_current_ma(80.0)
    with pytest.raises(StimulatorError, match="refused: parameter error"):
        stim.set_frequency_hz(25.0)


def test_the_emergency_switch_stops_the_run(emulator: RehaStim2Emulator,
                                            stim: RehaStim2Stimulator) -> None:
    switch = EmergencySwitch(stim)
    arm(stim)
    stim.set_pw_us(150.0)
    assert wait_for(emulator.stimulating)
    assert not switch.pressed()
    emulator.press_emergency_switch()
    assert wait_for(switch.pressed)
    with pytest.raises(StimulatorError, match="emergency switch"):
        stim.set_pw_us(150.0)
    stim.set_pw_us(0.0)  # PW 0 never raises: the runner's PW 0 and stop go through
    stim.stop()
    assert not emulator.stimulating()


def test_a_killed_bridge_stops_stimulating_by_the_devices_watchdog(
        emulator: RehaStim2Emulator, processes: Processes) -> None:
    code = ("import sys, time\n"
            "from bridge.devices.rehastim import RehaStim2Stimulator\n"
            "s = RehaStim2Stimulator(sys.argv[1])\n"
            "s.set_pw_us(0); s.set_current_ma(60); s.set_frequency_hz(30)\n"
            "s.set_pw_us(200)\n"
            "print('stimulating', flush=True)\n"
            "time.sleep(60)\n")
    processes.start("stimulating-child", [sys.executable, "-c", code, emulator.port],
                    {**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    processes.wait_log("stimulating-child", "stimulating\n", timeout_s=60.0)
    assert wait_for(emulator.stimulating, 10.0)
    processes.kill("stimulating-child")  # no stop, no goodbye
    assert wait_for(lambda: not emulator.stimulating(), 10.0)
    assert emulator.watchdog_expired == 1 and emulator.stops == 0  # the watchdog, no stop
    assert emulator.violations == []


class ListSink:
    def __init__(self) -> None:
        self.pw_us: list[float] = []

    def add(self, t_s: float, ref_deg: float, angle_deg: float, pw_us: float,
            extra: dict[str, float]) -> None:
        self.pw_us.append(pw_us)


def test_the_run_records_the_frequency_the_device_delivers(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    from bridge.clock import SimulatedClock
    from bridge.drivers import Device, LatchingStopButton, SimulatedDevice
    from bridge.plan import RunPlan
    from bridge.runner import Runner
    from bridge.service import finish_report
    from tests.bridge.rig import OFFLINE, controlled_plan

    assert sm2.delivered_frequency_hz(25.0) == 25.0  # 40 ms is on the 0.5 ms grid
    clock = SimulatedClock()
    knee = SimulatedDevice.from_preset("healthy", 3, clock)
    runner = Runner(Device(stim, knee, LatchingStopButton()), clock, config=OFFLINE,
                    pause_gc=False)
    plan = RunPlan.from_json(controlled_plan(duration_s=0.1, frequency_hz=33.0), OFFLINE)
    outcome = runner.execute(plan, ListSink())
    # 33 Hz asks for 30.3 ms; the device's grid makes it 30.5 ms
    assert outcome.delivered_frequency_hz == pytest.approx(1000.0 / 30.5)
    assert emulator.frequency_hz == pytest.approx(outcome.delivered_frequency_hz)
    assert finish_report(outcome, 1)["delivered_frequency_hz"] == pytest.approx(32.787, abs=1e-3)


def test_a_refused_initialisation_stops_the_run_not_the_bridge(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    from bridge.clock import SimulatedClock
    from bridge.drivers import Device, LatchingStopButton, SimulatedDevice
    from bridge.plan import RunPlan
    from bridge.runner import Runner
    from tests.bridge.rig import OFFLINE, controlled_plan

    clock = SimulatedClock()
    knee = SimulatedDevice.from_preset("healthy", 3, clock)
    runner = Runner(Device(stim, knee, LatchingStopButton()), clock, config=OFFLINE,
                    pause_gc=False)
    plan = RunPlan.from_json(controlled_plan(duration_s=0.2), OFFLINE)
    emulator.refuse[sm2.Command.INIT_CHANNEL_LIST_MODE] = -3  # wrong mode
    sink = ListSink()
    outcome = runner.execute(plan, sink)
    assert (outcome.status, outcome.stop_cause, outcome.n_samples) == (
        "stopped", "bridge_error", 0)
    assert sink.pw_us == [] and not emulator.stimulating()
    assert not any(u.pw_us > 0 for u in emulator.updates)
    # the next run arms and stimulates
    outcome = runner.execute(plan, sink)
    assert outcome.status == "completed" and max(sink.pw_us) > 0
    assert emulator.violations == []


def test_an_electrode_error_mid_run_ends_the_run_with_its_cause(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    from bridge.clock import SimulatedClock
    from bridge.drivers import Device, LatchingStopButton, SimulatedDevice
    from bridge.plan import RunPlan
    from bridge.runner import Runner
    from tests.bridge.rig import OFFLINE, controlled_plan

    clock = SimulatedClock()
    knee = SimulatedDevice.from_preset("healthy", 3, clock)

    def electrode_off_at_1_s(t_s: float, ref: float, angle: float, pw: float) -> None:
        if t_s == 1.0:
            emulator.stimulation_error(-2)
            assert wait_for(lambda: stim.error is not None)

    runner = Runner(Device(stim, knee, LatchingStopButton()), clock, config=OFFLINE,
                    pause_gc=False, on_sample=electrode_off_at_1_s)
    outcome = runner.execute(RunPlan.from_json(controlled_plan(duration_s=3.0), OFFLINE),
                             ListSink())
    assert (outcome.status, outcome.stop_cause) == ("stopped", "electrode_error")
    assert outcome.stop_t_s is not None and 1.0 < outcome.stop_t_s < 3.0
    assert not emulator.stimulating() and emulator.violations == []


def test_a_stop_the_device_does_not_confirm_makes_even_a_completed_run_stopped(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    from bridge.clock import SimulatedClock
    from bridge.drivers import Device, LatchingStopButton, SimulatedDevice
    from bridge.plan import RunPlan
    from bridge.runner import Runner
    from tests.bridge.rig import OFFLINE, controlled_plan

    clock = SimulatedClock()
    knee = SimulatedDevice.from_preset("healthy", 3, clock)

    def deaf_to_stops_at_the_end(t_s: float, ref: float, angle: float, pw: float) -> None:
        if t_s >= 0.45:  # the last ticks: every PW update and stop from now on is lost
            emulator.lose_frames.update({START_CLM: LOSE_ALL, STOP_CLM: LOSE_ALL})

    runner = Runner(Device(stim, knee, LatchingStopButton()), clock, config=OFFLINE,
                    pause_gc=False, on_sample=deaf_to_stops_at_the_end)
    outcome = runner.execute(RunPlan.from_json(controlled_plan(duration_s=0.5), OFFLINE),
                             ListSink())
    assert (outcome.status, outcome.stop_cause) == ("stopped", "stop_unconfirmed")
    assert not stim.connected  # silent: the device's watchdog ends it


# ------------------------------------------------------------------------ the stop paths
# Each asserts on the device's own record of the pulses it delivered (the emulator's), from
# the moment the stop reached the adapter; the bounds are the targets, which hold
# with room to spare on an idle machine (a stop acked: ~40 ms; one stop lost: ~0.15 s;
# every stop lost: <= 0.25 s + the device's 1.2 s watchdog).

def stimulate(emulator: RehaStim2Emulator, stim: RehaStim2Stimulator,
              pw_us: float = 200.0) -> None:
    """Arm a run and stimulate at ``pw_us`` until the device delivers such pulses."""
    arm(stim)
    stim.set_pw_us(pw_us)
    assert wait_for(lambda: emulator.last_pulse_s() is not None)


def pulses_after(emulator: RehaStim2Emulator, t_s: float) -> float:
    """Seconds from ``t_s`` to the last stimulating pulse the device delivered (<= 0: none
    after it)."""
    last = emulator.last_pulse_s()
    assert last is not None
    return last - t_s


def test_a_stop_is_confirmed_by_the_devices_mode_and_pulses_cease(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    stimulate(emulator, stim)
    stop_s = time.monotonic()
    stim.stop()  # returns only once GetStimulationMode said start mode
    assert emulator.mode == START_MODE and emulator.stops >= 1  # (2 if an answer was late)
    assert emulator.commands[-1] == GET_MODE
    assert pulses_after(emulator, stop_s) <= 0.5
    # PW 0 with current 0 went first, before the stop
    assert (emulator.updates[-1].pw_us, emulator.updates[-1].current_ma) == (0, 0)
    # between runs the device stays connected (watchdogs) and delivers nothing
    idle_s = time.monotonic()
    time.sleep(1.5 * emulator.watchdog_s)
    assert emulator.pulses_between(idle_s, time.monotonic()) == []
    assert emulator.watchdog_expired == 0 and stim.connected
    assert emulator.violations == []


def test_a_lost_stop_ack_is_answered_by_the_mode_query(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    stimulate(emulator, stim)
    emulator.lose_acks[STOP_CLM] = 1  # the device stopped; its answer is lost
    stim.stop()  # confirmed: the mode query says start mode
    assert emulator.stops >= 1 and emulator.mode == START_MODE
    assert GET_MODE in emulator.commands
    assert emulator.violations == []


def test_a_lost_stop_is_retried_and_pulses_cease_within_half_a_second(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    stimulate(emulator, stim)
    # the PW 0 updates and the first stop never reach the device: only the retry stops it
    emulator.lose_frames.update({START_CLM: LOSE_ALL, STOP_CLM: 1})
    stop_s = time.monotonic()
    stim.stop()  # confirmed by a later attempt
    assert emulator.stops >= 1 and emulator.mode == START_MODE
    assert pulses_after(emulator, stop_s) <= 0.5
    assert emulator.watchdog_expired == 0
    emulator.lose_frames.clear()
    stimulate(emulator, stim)  # the next run works
    stim.stop()
    assert emulator.violations == []


@pytest.mark.slow
def test_a_stop_never_confirmed_falls_silent_so_the_devices_watchdog_ends_the_pulses(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    stimulate(emulator, stim)
    emulator.lose_frames.update({START_CLM: LOSE_ALL, STOP_CLM: LOSE_ALL})  # it stimulates on
    stop_s = time.monotonic()
    with pytest.raises(StimulatorError, match="did not confirm the stop") as stopped:
        stim.stop()
    assert stopped.value.stop_cause == "stop_unconfirmed"
    assert not stim.connected  # no watchdog fed, the port closed
    assert wait_for(lambda: emulator.watchdog_expired == 1)
    assert 0 < pulses_after(emulator, stop_s) <= 1.5  # ended by the device's watchdog
    assert emulator.stops == 0 and not emulator.stimulating()
    # the device asks for Init again; the adapter, which reopened the port, answers it
    assert wait_for(lambda: stim.connected)
    emulator.lose_frames.clear()
    stimulate(emulator, stim)  # and the next run works
    stim.stop()
    assert emulator.violations == []


def test_pw_0_does_not_wait_behind_an_update_awaiting_its_ack(
        emulator: RehaStim2Emulator) -> None:
    # an acknowledgement timeout far longer than the wait below: a PW 0 queued behind the
    # unanswered update would not reach the device in time
    stim = RehaStim2Stimulator(emulator.port, ack_timeout_s=30.0)
    try:
        stimulate(emulator, stim, 150.0)
        assert wait_for(lambda: stim.device_pw_us == 150)
        emulator.lose_acks[START_CLM] = 1
        stim.set_pw_us(250.0)  # executed, but its answer never comes
        assert wait_for(lambda: emulator.pw_us == 250)
        stim.set_pw_us(0.0)  # a pause
        assert wait_for(lambda: emulator.pw_us == 0)
        assert (emulator.updates[-1].pw_us, emulator.updates[-1].current_ma) == (0, 0)
        stim.stop()
    finally:
        stim.close()
    assert emulator.violations == []


def test_pw_0_and_the_stop_go_out_with_an_error_pending(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    stimulate(emulator, stim, 150.0)
    emulator.refuse[START_CLM] = -8  # busy: the update is refused, the device goes on at 150
    stim.set_pw_us(250.0)
    assert wait_for(lambda: stim.error is not None)
    # the refused update never took effect (the device goes on at 150 us, or, on a loaded
    # machine where the error took long to read, its starved watchdog stopped it already)
    assert emulator.pw_us == 150 or not emulator.stimulating()
    stop_s = time.monotonic()
    stim.set_pw_us(0.0)
    stim.stop()
    assert pulses_after(emulator, stop_s) <= 0.5 and emulator.mode == START_MODE
    assert emulator.violations == []


def test_an_electrode_error_ends_the_pulses_and_names_its_cause(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    stimulate(emulator, stim)
    error_s = time.monotonic()
    emulator.stimulation_error(-2)
    assert wait_for(lambda: stim.error is not None)
    with pytest.raises(StimulatorError, match="electrode") as raised:
        stim.set_pw_us(200.0)
    assert raised.value.stop_cause == "electrode_error"
    stim.set_pw_us(0.0)
    stim.stop()  # confirmed: the device is in start mode
    assert pulses_after(emulator, error_s) <= 0.5
    stimulate(emulator, stim)  # the next run clears the error
    stim.stop()
    assert emulator.violations == []


@pytest.mark.slow
def test_a_pulled_cable_ends_the_run_and_the_next_run_works_once_it_is_back(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    emulator = RehaStim2Emulator(link=str(tmp_path / "usb-Hasomed_RehaStim2-if00"))
    stim = RehaStim2Stimulator(emulator.port)
    try:
        stimulate(emulator, stim)
        pulled_s = time.monotonic()
        emulator.unplug()
        assert wait_for(lambda: stim.error is not None)  # the reader's error, not silence
        with pytest.raises(StimulatorError) as raised:
            stim.set_pw_us(200.0)
        assert raised.value.stop_cause == "stimulator_lost"
        stim.set_pw_us(0.0)
        with pytest.raises(StimulatorError) as stopped:
            stim.stop()
        assert stopped.value.stop_cause == "stimulator_lost"
        assert wait_for(lambda: emulator.watchdog_expired == 1)
        assert 0 < pulses_after(emulator, pulled_s) <= 1.5  # the device's watchdog
        with pytest.raises(StimulatorError, match="not connected"):
            arm(stim)  # no device: the run cannot start
        emulator.replug()  # the same path, a new tty behind it
        assert wait_for(lambda: stim.connected)
        stimulate(emulator, stim)
        stim.stop()
        assert stim.reconnects == 1
        assert "RehaStim2 lost (read failed" in caplog.text  # never silent
        assert "connected again" in caplog.text
    finally:
        stim.close()
        emulator.close()
    assert emulator.violations == []


@pytest.mark.slow
def test_a_pending_error_stops_the_watchdog_so_the_device_stops_by_itself(
        emulator: RehaStim2Emulator, stim: RehaStim2Stimulator) -> None:
    stimulate(emulator, stim, 150.0)
    emulator.refuse[START_CLM] = -8  # busy
    stim.set_pw_us(250.0)
    assert wait_for(lambda: stim.error is not None)
    assert wait_for(lambda: emulator.pw_us == 0)  # the adapter's own PW 0 with the error
    # the runner would stop now; were it hung, the adapter no longer keeps the device alive:
    # no watchdog, so the device resets itself
    assert wait_for(lambda: emulator.watchdog_expired == 1, 2 * emulator.watchdog_s + 1.0)
    assert not emulator.stimulating()


def test_a_failing_port_handed_over_open_ends_the_adapter_with_a_clear_log_line(
        emulator: RehaStim2Emulator, caplog: pytest.LogCaptureFixture) -> None:
    import serial

    port = serial.Serial(emulator.port, sm2.BAUD_RATE, parity=serial.PARITY_EVEN,
                         timeout=0.02)
    stim = RehaStim2Stimulator(port)
    try:
        stimulate(emulator, stim)
        emulator.unplug()
        assert wait_for(lambda: stim.error is not None)
        # the reader thread logs right after it sets the error: wait for the line too
        assert wait_for(lambda: "out of use until the bridge restarts" in caplog.text)
        with pytest.raises(StimulatorError) as stopped:
            stim.stop()
        assert stopped.value.stop_cause == "stimulator_lost"
    finally:
        stim.close()


def test_an_init_of_another_protocol_version_is_not_answered() -> None:
    emulator = RehaStim2Emulator(version=2)
    try:
        with pytest.raises(StimulatorError, match="protocol version 2"):
            RehaStim2Stimulator(emulator.port, connect_timeout_s=0.5)
        assert not emulator.connected
    finally:
        emulator.close()


def test_the_emulator_answers_a_damaged_frame_with_minus_1_and_echoes_an_unknown_command(
        emulator: RehaStim2Emulator) -> None:
    import serial

    port = serial.Serial(emulator.port, sm2.BAUD_RATE, parity=serial.PARITY_EVEN,
                         timeout=0.05)
    reader = sm2.FrameReader()

    def next_packet() -> sm2.Packet:
        """The device's next frame; its Init is answered on the way."""
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            for frame in reader.feed(port.read(64)):
                packet = sm2.decode(frame)
                if packet.command != sm2.Command.INIT:
                    return packet
                port.write(sm2.encode(packet.number, sm2.Command.INIT_ACK, b"\x00"))
        raise AssertionError("the emulator did not answer")

    try:
        port.write(sm2.encode(0, sm2.Command.WATCHDOG))  # before the handshake: a violation
        assert wait_for(lambda: bool(emulator.violations))
        emulator.violations.clear()
        while not emulator.connected:
            next_packet_or_none = reader.feed(port.read(64))
            for frame in next_packet_or_none:
                packet = sm2.decode(frame)
                port.write(sm2.encode(packet.number, sm2.Command.INIT_ACK, b"\x00"))
        damaged = bytearray(sm2.encode(0, sm2.Command.GET_STIMULATION_MODE))
        damaged[2] ^= 0x01  # the checksum damaged on the wire
        port.write(bytes(damaged))
        assert next_packet() == sm2.Packet(0, sm2.Command.GET_STIMULATION_MODE_ACK, b"\xff")
        port.write(sm2.encode(1, 0x50))
        assert next_packet() == sm2.Packet(1, sm2.Command.UNKNOWN_COMMAND, b"\x50")
        assert [v.split(" ")[0] for v in emulator.violations] == ["bad", "unknown"]
    finally:
        port.close()


# -------------------------------------------------------------------- FTDI latency timer
def fake_sysfs(root: Path, tty: str, value_ms: int) -> Path:
    """A ``/sys/bus/usb-serial/devices`` tree with one port and its latency timer."""
    (root / tty).mkdir(parents=True)
    (root / tty / "latency_timer").write_text(f"{value_ms}\n")
    return root / tty / "latency_timer"


def test_the_latency_timer_is_set_to_1_ms_through_a_by_id_link(tmp_path: Path) -> None:
    from bridge.devices.serialport import ftdi_latency_timer_ms

    timer = fake_sysfs(tmp_path / "sys", "ttyUSB0", 16)
    (tmp_path / "dev").mkdir()
    (tmp_path / "dev" / "ttyUSB0").touch()
    link = tmp_path / "usb-Hasomed_RehaStim2-if00-port0"
    link.symlink_to(tmp_path / "dev" / "ttyUSB0")
    assert ftdi_latency_timer_ms(str(link), sysfs_root=str(tmp_path / "sys")) == 1
    assert timer.read_text().strip() == "1"


def test_a_latency_timer_left_larger_is_warned_about(tmp_path: Path,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    from bridge.devices.serialport import ftdi_latency_timer_ms

    fake_sysfs(tmp_path, "ttyUSB1", 16)
    assert ftdi_latency_timer_ms("/dev/ttyUSB1", sysfs_root=str(tmp_path), set_ms=None) == 16
    assert "latency timer of /dev/ttyUSB1 is 16 ms" in caplog.text
    assert ftdi_latency_timer_ms("/dev/ttyACM0", sysfs_root=str(tmp_path)) is None  # none


def test_the_adapter_sets_the_latency_timer_when_it_opens_the_port(
        emulator: RehaStim2Emulator, tmp_path: Path) -> None:
    timer = fake_sysfs(tmp_path, os.path.basename(emulator.port), 16)
    stim = RehaStim2Stimulator(emulator.port, latency_sysfs=str(tmp_path))
    try:
        assert stim.latency_timer_ms == 1 and timer.read_text().strip() == "1"
    finally:
        stim.close()


def test_the_benchs_controller_to_pulse_delay_follows_each_tick_to_its_first_pulse() -> None:
    from nmes_cli.bench_rehastim import controller_to_pulse_s
    from tests.bridge.emulators import Update

    commands = [(0.000, 100.0), (0.005, 110.0), (0.010, 120.0)]
    # the device executed tick 0's PW, then tick 2's (tick 1's was coalesced away)
    updates = [Update(0.020, 100, 80), Update(0.050, 120, 80)]
    delays, reached = controller_to_pulse_s(commands, updates, [0.0, 0.04, 0.08])
    assert delays == pytest.approx([0.04, 0.075, 0.07]) and reached == 2
