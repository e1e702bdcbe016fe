"""``nmes bench bridge --device rehastim2-emulated``: the RehaStim2's actuation, measured.

Controlled runs at 200 Hz (RISE, empirical gains) on the real clock, the PW going through the
RehaStim2 adapter (:mod:`bridge.devices.rehastim`) to the emulated device of
``tests/bridge/emulators.py`` on a pty (response times of 10-100 ms, 17 ms on average, the
pulses on the stimulation period's grid), while a virtual knee follows the same PW for the
goniometer. The emulator is test code: this target runs from a source checkout only.

Measured from the emulator's record of what the device executed and delivered, beside the
runner's record of what the controller commanded (its ``on_sample`` hook, at each tick):

- ``updates_per_s``: PW updates the device executed per second (at most one per stimulation
  period is useful: the device applies the newest at its next pulse; 25/s at 25 Hz);
- ``controller_to_pulse_ms_p50/p90/p99/max``: for each tick, from its PW command to the first
  pulse that carries that command's PW or a newer one's (the adapter's coalescing, the
  device's response time and the wait for the next pulse on the period's grid, all in);
- ``ticks_reaching_the_device_percent``: ticks whose own PW value was executed by the device
  (the others were coalesced: a newer value went instead);
- ``stop_<case>_last_pulse_ms`` and ``stop_<case>_confirmed_ms``: one stop per run and case
  while stimulating at 200 us, from the call of ``stop()`` to the last pulse with PW > 0 the
  device delivered (<= 0: none after the call) and to its confirmation (None: the adapter
  fell silent), for the stop acknowledged (``acked``), the PW 0 and the first stop lost
  (``one_lost``), every PW 0 and stop lost (``all_lost``: the device's watchdog ends it).

Wall-clock figures on a shared machine: noisy, compare medians.
"""

from __future__ import annotations

import argparse
import bisect
import importlib
import itertools
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

DEVICES = ("rehastim2-emulated",)
DEFAULT_RUN_S = 20.0
STOP_CASES = ("acked", "one_lost", "all_lost")


def _emulators() -> Any:
    """``tests.bridge.emulators`` of this source tree (the emulator is test code)."""
    root = Path(__file__).resolve().parents[1]
    if not (root / "tests" / "bridge" / "emulators.py").exists():
        raise SystemExit("nmes bench bridge --device rehastim2-emulated needs a source "
                         "checkout (the emulator is tests/bridge/emulators.py)")
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return importlib.import_module("tests.bridge.emulators")


class _Tee:
    """The PW to the RehaStim2 adapter and to the virtual knee the goniometer reads."""

    def __init__(self, stimulator: Any, knee: Any) -> None:
        self.stimulator, self.knee = stimulator, knee
        self.frequency_hz: float | None = None

    def set_pw_us(self, pw_us: float) -> None:
        self.stimulator.set_pw_us(pw_us)
        self.knee.set_pw_us(pw_us)

    def set_current_ma(self, current_ma: float) -> None:
        self.stimulator.set_current_ma(current_ma)
        self.knee.set_current_ma(current_ma)

    def set_frequency_hz(self, frequency_hz: float) -> None:
        self.stimulator.set_frequency_hz(frequency_hz)
        self.knee.set_frequency_hz(frequency_hz)
        self.frequency_hz = self.stimulator.frequency_hz

    def stop(self) -> None:
        try:
            self.stimulator.stop()
        finally:
            self.knee.stop()


def device_pw_us(pw_us: float) -> int:
    """The PW the adapter sends for a commanded one (whole us; below 20 us: 0)."""
    return int(pw_us) if pw_us >= 20 else 0


def controller_to_pulse_s(commands: list[tuple[float, float]], updates: list[Any],
                          pulse_times: list[float]) -> tuple[list[float], int]:
    """Per tick, from its command to the first pulse carrying its PW or a newer one's (s);
    and how many ticks' own value the device executed.

    ``commands``: (time, pw_us) of every tick; ``updates``: the device's executed updates
    (``t_s``, ``pw_us``) in order; ``pulse_times``: the times of every pulse the device
    delivered (PW 0 pulses included: a PW 0 command shows as the pulse slot it empties).
    """
    times = [t for t, _ in commands]
    # the command each update carried: the newest command with its value sent before it
    carried: list[int] = []
    for update in updates:
        i = bisect.bisect_right(times, update.t_s) - 1
        while i >= 0 and device_pw_us(commands[i][1]) != update.pw_us:
            i -= 1
        carried.append(max(i, carried[-1] if carried else -1))
    reached = len({j for j in carried if j >= 0})
    delays: list[float] = []
    k = 0
    for i, (t_cmd, _) in enumerate(commands):
        while k < len(updates) and carried[k] < i:
            k += 1
        if k == len(updates):
            break
        p = bisect.bisect_left(pulse_times, updates[k].t_s)
        if p < len(pulse_times):
            delays.append(pulse_times[p] - t_cmd)
    return delays, reached


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Runs of ``--duration-s`` (default 20 s) each, ``--repeats`` of them; medians."""
    from bridge.clock import MonotonicClock
    from bridge.devices.rehastim import RehaStim2Stimulator
    from bridge.drivers import Device, LatchingStopButton, SimulatedDevice
    from bridge.plan import RunPlan
    from bridge.runner import Runner
    from bridge.safety import MAX_PW_HOLD_LIMIT_S, SafetyConfig
    from nmes_cli.bench_bridge import soak_plan

    if args.device not in DEVICES:
        raise SystemExit(f"--device {args.device!r}: known devices are {', '.join(DEVICES)}")
    emulators = _emulators()
    run_s = float(getattr(args, "duration_s", None) or DEFAULT_RUN_S)
    repeats = max(1, int(getattr(args, "repeats", 1) or 1))
    clock = MonotonicClock()
    config = SafetyConfig(link_lost_s=None, max_pw_hold_s=MAX_PW_HOLD_LIMIT_S)
    per_run: list[dict[str, float]] = []
    for repeat in range(repeats):
        emulator = emulators.RehaStim2Emulator(seed=repeat)
        stim = RehaStim2Stimulator(emulator.port)
        knee = SimulatedDevice.from_preset("healthy", 1, clock)
        commands: list[tuple[float, float]] = []

        def record(t_s: float, ref: float, angle: float, pw: float,
                   commands: list[tuple[float, float]] = commands) -> None:
            commands.append((time.monotonic(), pw))

        tee = _Tee(stim, knee)
        runner = Runner(Device(tee, knee, LatchingStopButton()), clock, config=config,
                        on_sample=record)
        try:
            plan = RunPlan.from_json(soak_plan(repeat + 1, run_s), config)
            started = len(emulator.updates)
            outcome = runner.execute(plan, _NullSink())
            period = 1.0 / (emulator.frequency_hz or 25.0)
            first, last = commands[0][0], commands[-1][0]
            updates = [u for u in emulator.updates[started:] if first <= u.t_s <= last]
            slots = [first + k * period for k in range(int((last - first) / period) + 2)]
            pulses = _pulse_slots(emulator, slots, first)
            delays, reached = controller_to_pulse_s(commands, updates, pulses)
        finally:
            stim.close()
            emulator.close()
        per_run.append({
            "status": 1.0 if outcome.status == "completed" else 0.0,
            "ticks": float(len(commands)),
            "controller_changes_per_s": sum(
                device_pw_us(a[1]) != device_pw_us(b[1])
                for a, b in itertools.pairwise(commands)) / (last - first),
            "updates_per_s": len(updates) / (last - first),
            "ticks_reaching_the_device_percent": 100.0 * reached / len(commands),
            "controller_to_pulse_ms_p50": 1e3 * _percentile(delays, 50),
            "controller_to_pulse_ms_p90": 1e3 * _percentile(delays, 90),
            "controller_to_pulse_ms_p99": 1e3 * _percentile(delays, 99),
            "controller_to_pulse_ms_max": 1e3 * max(delays),
        })
    for repeat, row in enumerate(per_run):
        for case in STOP_CASES:
            last_s, confirmed_s = measure_stop(emulators, case, seed=100 + repeat)
            row[f"stop_{case}_last_pulse_ms"] = 1e3 * last_s
            row[f"stop_{case}_confirmed_ms"] = (float("nan") if confirmed_s is None
                                                else 1e3 * confirmed_s)
    result: dict[str, Any] = {"device": args.device, "run_s": run_s, "runs": repeats,
                              "runs_completed": int(sum(r["status"] for r in per_run)),
                              "frequency_hz": 25.0}
    for key in per_run[0]:
        if key != "status":
            values = [r[key] for r in per_run if not math.isnan(r[key])]
            result[key] = round(statistics.median(values), 2) if values else None
    return result


def measure_stop(emulators: Any, case: str, *, seed: int) -> tuple[float, float | None]:
    """One stop while stimulating: (from the call to the last pulse with PW > 0, to its
    confirmation or None), in s, on the device's record."""
    from bridge.devices.rehastim import RehaStim2Stimulator, StimulatorError

    lost = {"acked": {}, "one_lost": {emulators.START_CLM: emulators.LOSE_ALL,
                                      emulators.STOP_CLM: 1},
            "all_lost": {emulators.START_CLM: emulators.LOSE_ALL,
                         emulators.STOP_CLM: emulators.LOSE_ALL}}[case]
    emulator = emulators.RehaStim2Emulator(seed=seed)
    stim = RehaStim2Stimulator(emulator.port)
    try:
        stim.set_pw_us(0.0)
        stim.set_current_ma(80.0)
        stim.set_frequency_hz(25.0)
        stim.set_pw_us(200.0)
        deadline = time.monotonic() + 5.0
        while emulator.last_pulse_s() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(0.2)
        emulator.lose_frames.update(lost)
        called = time.monotonic()
        try:
            stim.stop()
            confirmed: float | None = time.monotonic() - called
        except StimulatorError:
            confirmed = None
            while emulator.watchdog_expired == 0 and time.monotonic() < called + 5.0:
                time.sleep(0.01)
        last = emulator.last_pulse_s()
        return (last - called if last is not None else float("nan")), confirmed
    finally:
        stim.close()
        emulator.close()


def _pulse_slots(emulator: Any, slots: list[float], first: float) -> list[float]:
    """The device's pulse times: every slot of its period grid (PW > 0 pulses as recorded,
    the empty slots of PW 0 as well), aligned to the grid of the recorded pulses."""
    recorded = [p.t_s for p in emulator.pulses if p.t_s >= first]
    if not recorded:
        return slots
    period = slots[1] - slots[0] if len(slots) > 1 else 0.04
    offset = (recorded[0] - first) % period
    return [t + offset for t in slots]


class _NullSink:
    """Samples are not kept (the hook records what the bench needs)."""

    def add(self, t_s: float, ref_deg: float, angle_deg: float, pw_us: float,
            extra: dict[str, float]) -> None:
        """Drop the sample."""
