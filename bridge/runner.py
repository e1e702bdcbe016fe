"""The real-time runner: one planned run, sample by sample, on a clock, behind the safety layer.

Every sample k is due at the absolute deadline ``t0 + k ts`` (200 Hz for controlled runs,
50 Hz for identification and rho tests). At each tick the runner reads the goniometer, asks
the :class:`~bridge.safety.SafetyMonitor` whether to stop, asks the run program (the same
``nmes.protocols`` program the offline simulator executes) for its PW, delivers it through the
:class:`~bridge.safety.GuardedStimulator` and hands the sample to the journal's chunk buffer
(an in-memory append; SQLite is written by another thread). When a stop cause appears the PW
goes to 0 in that same tick, then the stimulator's stop() is called.

A tick whose work ends after the next deadline misses it; the runner then takes the sample
whose slot it is in (skipping the ones it overran) rather than running behind. Missed
deadlines are reported, not a stop cause: the run stops when the PW has been held longer than
``SafetyConfig.max_pw_hold_s`` without a control update, or the angle is older than
``max_angle_age_s`` (bridge/safety.py says why these limits).

When the hold rule stops a run, its :class:`RunEnd` says where the time between the last PW
command and the check that found it too old went (:class:`Stall`): the rest of the tick that
commanded it (sample handed to the journal, the ``on_sample`` hook, the bookkeeping), the
sleep to the next deadline and how late the wake-up was, and that tick's reference, goniometer
read and reading age. The loop takes a few clock stamps per tick for this, nothing else.

Python's cyclic garbage collector stops every thread while it scans; in a process with a web
client and a database driver loaded a full collection takes hundreds of ms (measured: 0.53 s),
i.e. a hundred missed ticks. The runner therefore collects once before the first tick and
keeps automatic collection off for the run (reference counting still frees everything that
is not cyclic); it is switched back on when the run ends.
"""

from __future__ import annotations

import gc
import logging
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from typing import Any, Protocol

import numpy as np

from bridge.clock import Clock
from bridge.drivers import Device
from bridge.plan import RhoTestSequence, RunPlan, build_program
from bridge.realtime import CounterWindow, KernelProbe, ThreadCounters
from bridge.safety import (
    GuardedStimulator,
    LinkMonitor,
    SafetyConfig,
    SafetyMonitor,
    StopCause,
    StopSignal,
)
from nmes.protocols import ControlledRun, RunProgram, n_samples

log = logging.getLogger(__name__)

SampleHook = Callable[[float, float, float, float], None]
"""Called after every delivered sample with (t_s, ref_deg, angle_deg, pw_us)."""


class SampleSink(Protocol):
    """Where the runner puts its samples (the journal's chunk buffer)."""

    def add(self, t_s: float, ref_deg: float, angle_deg: float, pw_us: float,
            extra: dict[str, float]) -> None:
        """Append one sample (must not block)."""
        ...


@dataclass(frozen=True)
class TimingStats:
    """Real-time behaviour of one run.

    Attributes
    ----------
    n_ticks : ticks executed.
    tick_p50_ms, tick_p99_ms, tick_max_ms : compute time of a tick, from the goniometer read
        to the sample handed to the journal (ms).
    jitter_ms : 99th percentile of the wake-up lateness (tick start minus its deadline, ms).
    late_p50_ms : median wake-up lateness (ms).
    missed_deadlines : deadlines missed (a tick's work ended after the next deadline; every
        overrun slot counts).
    """

    n_ticks: int
    tick_p50_ms: float
    tick_p99_ms: float
    tick_max_ms: float
    jitter_ms: float
    late_p50_ms: float
    missed_deadlines: int

    @classmethod
    def from_samples(cls, compute_s: list[float], late_s: list[float], missed: int,
                     ) -> TimingStats:
        """Statistics of per-tick compute times and lateness (both in s)."""
        if not compute_s:
            return cls(0, 0.0, 0.0, 0.0, 0.0, 0.0, missed)
        c = np.asarray(compute_s) * 1e3
        late = np.maximum(np.asarray(late_s) * 1e3, 0.0)
        return cls(len(compute_s), float(np.percentile(c, 50)), float(np.percentile(c, 99)),
                   float(c.max()), float(np.percentile(late, 99)), float(np.percentile(late, 50)),
                   missed)

    def report(self) -> dict[str, float | int]:
        """The ``timing`` object of the finish report."""
        return {"tick_p50_ms": self.tick_p50_ms, "tick_p99_ms": self.tick_p99_ms,
                "jitter_ms": self.jitter_ms, "missed_deadlines": self.missed_deadlines}


PROBE_EVERY_S = 0.25
"""How often the loop samples the kernel's counters (:class:`~bridge.realtime.KernelProbe`,
about 25 us each), so that a stall's account can say what the kernel saw around it."""

STALL_PHASES = ("sink", "hook", "bookkeeping", "sleep", "wake_up", "reference", "read",
                "reading_age")
"""The consecutive phases between a tick's PW command and the next tick's hold check."""


@dataclass(frozen=True)
class Stall:
    """Where the time went when the PW was held too long (a ``deadline_missed`` stop; ms).

    The phases follow each other from the PW command of the last tick that delivered one to
    the hold check of the tick that stopped, so they add up to ``held_ms``.

    Attributes
    ----------
    held_ms : time from the last PW command to the check that stopped the run.
    limit_ms : ``max_pw_hold_s``.
    wake_late_ms : how long after its deadline the stopping tick woke up (its sleep returned
        and the thread ran Python again: includes waiting for the CPU and for the GIL).
    sink_ms, hook_ms, bookkeeping_ms : the commanding tick after its PW: the sample handed to
        the journal's buffer, the ``on_sample`` hook, the loop's own bookkeeping (timing
        statistics, missed slots).
    sleep_ms : the planned sleep to the stopping tick's deadline (0 if it had passed).
    wake_up_ms : from that deadline (or the end of the commanding tick, if later) until the
        thread ran again.
    reference_ms, read_ms, reading_age_ms : the stopping tick before its check: the
        program's reference, the goniometer read, the reading's age.
    phase : the phase that took longest, the planned sleep left out.
    window_ms, steal_ms, run_queue_wait_ms, cpu_ms, major_faults, involuntary_switches : what
        the kernel counted in a window that holds the stall (from the loop's sample of
        :class:`~bridge.realtime.ThreadCounters` one to two :data:`PROBE_EVERY_S` before the
        commanding tick, to the check): the machine's steal time (the hypervisor ran
        something else on its virtual CPUs), the control thread's time runnable but waiting,
        its CPU time, major faults and preemptions. None where the kernel does not say.
    """

    held_ms: float
    limit_ms: float
    wake_late_ms: float
    sink_ms: float
    hook_ms: float
    bookkeeping_ms: float
    sleep_ms: float
    wake_up_ms: float
    reference_ms: float
    read_ms: float
    reading_age_ms: float
    phase: str
    window_ms: float | None = None
    steal_ms: float | None = None
    run_queue_wait_ms: float | None = None
    cpu_ms: float | None = None
    major_faults: int | None = None
    involuntary_switches: int | None = None

    @classmethod
    def from_stamps(cls, limit_s: float, deadline: float, pw: float, sunk: float,
                    hooked: float, ended: float, woke: float, referenced: float,
                    read: float, checked: float,
                    kernel: CounterWindow | None = None) -> Stall:
        """The stall from the loop's clock stamps (s): the commanding tick's PW command,
        sample handed over, hook done, end; the stopping tick's deadline, wake-up, reference
        computed, reading read and hold check; ``kernel``: :meth:`ThreadCounters.minus` over
        a window that holds them."""
        slept_to = max(ended, min(deadline, woke))
        phases = {"sink": sunk - pw, "hook": hooked - sunk, "bookkeeping": ended - hooked,
                  "sleep": slept_to - ended, "wake_up": woke - slept_to,
                  "reference": referenced - woke, "read": read - referenced,
                  "reading_age": checked - read}
        ms = {name: round(max(v, 0.0) * 1e3, 3) for name, v in phases.items()}
        phase = max((n for n in STALL_PHASES if n != "sleep"), key=lambda n: ms[n])
        stall = cls(held_ms=round((checked - pw) * 1e3, 3), limit_ms=round(limit_s * 1e3, 3),
                    wake_late_ms=round(max(woke - deadline, 0.0) * 1e3, 3), sink_ms=ms["sink"],
                    hook_ms=ms["hook"], bookkeeping_ms=ms["bookkeeping"], sleep_ms=ms["sleep"],
                    wake_up_ms=ms["wake_up"], reference_ms=ms["reference"], read_ms=ms["read"],
                    reading_age_ms=ms["reading_age"], phase=phase)
        return replace(stall, **asdict(kernel)) if kernel is not None else stall

    def report(self) -> dict[str, float | int | str | None]:
        """The ``timing.stall`` object of the finish report."""
        return asdict(self)

    def describe(self) -> str:
        """One line for the bridge's log."""
        parts = ", ".join(f"{n} {getattr(self, n + '_ms'):.1f}" for n in STALL_PHASES)
        kernel = "" if self.window_ms is None else (
            f"; in the {self.window_ms:.0f} ms around it the kernel counted {self.steal_ms:.0f}"
            f" ms stolen by the hypervisor (all CPUs), {self.run_queue_wait_ms:.1f} ms of the "
            f"control thread runnable but waiting, {self.cpu_ms:.1f} ms on the CPU, "
            f"{self.major_faults} major faults, {self.involuntary_switches} preemptions")
        return (f"PW held {self.held_ms:.1f} ms (limit {self.limit_ms:g} ms), mostly in "
                f"{self.phase}; woke {self.wake_late_ms:.1f} ms after the deadline; phases "
                f"(ms): {parts}{kernel}")


@dataclass(frozen=True)
class RunEnd:
    """How a run ended, as reported to the backend with ``finish``."""

    run_id: int
    status: str
    stop_cause: str | None
    stop_t_s: float | None
    n_samples: int
    timing: TimingStats
    rho_result: dict[str, Any] | None = None
    stop_latency_s: float | None = None
    """For external stops: time from the request's arrival to PW 0 (s, real clock)."""
    stall: Stall | None = None
    """For ``deadline_missed`` stops: where the time went while the PW was held."""
    delivered_frequency_hz: float | None = None
    """The frequency the stimulator delivered (its ``frequency_hz`` once armed: the plan's on
    the device's period grid), None when it does not say or was not armed."""

    def as_dict(self) -> dict[str, Any]:
        """Everything, for logs and benchmarks."""
        return asdict(self)


class Runner:
    """Executes plans on a device, in real time on ``clock``.

    Parameters
    ----------
    device : stimulator, goniometer, stop button.
    clock : :class:`~bridge.clock.MonotonicClock` in service, a simulated clock in tests.
    config : safety limits.
    signal : external stop requests (browser stop, Ctrl-C); one is created if not given.
    link : last contact with the backend; None for runs without a backend (link rule off).
    on_sample : optional hook after every sample (live view, tests); it runs inside the tick.
    pause_gc : collect garbage before the run and switch the automatic collector off during it
        (on by default; a simulated clock does not need it).
    probe_kernel : sample the kernel's counters every :data:`PROBE_EVERY_S` for the account
        of a stall (on by default; a simulated clock's stalls are not the kernel's).
    """

    def __init__(self, device: Device, clock: Clock, *, config: SafetyConfig | None = None,
                 signal: StopSignal | None = None, link: LinkMonitor | None = None,
                 on_sample: SampleHook | None = None, pause_gc: bool = True,
                 probe_kernel: bool = True) -> None:
        self.pause_gc = pause_gc
        self.probe_kernel = probe_kernel
        self.device = device
        self.clock = clock
        self.config = config or SafetyConfig()
        self.signal = signal or StopSignal()
        self.link = link
        self.on_sample = on_sample
        self.stimulator = GuardedStimulator(device.stimulator)

    def execute(self, plan: RunPlan, sink: SampleSink) -> RunEnd:
        """Run ``plan`` to its end or its first stop cause; samples go to ``sink``.

        Never raises for a failing driver, during the run, when arming it (a stimulator
        that refuses its initialisation) or when stopping it: the run stops with the cause
        the driver's exception names (its ``stop_cause``: ``electrode_error``,
        ``stimulator_lost``, ``stop_unconfirmed``), else ``bridge_error`` (the exception is
        logged), stimulation off. A stop the stimulator cannot confirm makes even a
        completed run ``stopped`` with the stop's cause.
        """
        program = build_program(plan)
        monitor = SafetyMonitor(
            self.config, duration_s=plan.duration_s, stop_button=self.device.stop_button,
            signal=self.signal, link=self.link, track=plan.kind == "controlled")
        try:
            try:
                self.stimulator.arm(pw_upper_us=plan.pw_upper_us, current_ma=plan.current_ma,
                                    frequency_hz=plan.frequency_hz)
            except Exception as exc:  # e.g. the stimulator refuses its initialisation
                log.exception("run %s: the stimulator could not be armed", plan.run_id)
                end = RunEnd(run_id=plan.run_id, status="stopped",
                             stop_cause=stop_cause_of(exc).value, stop_t_s=0.0,
                             n_samples=0, timing=TimingStats.from_samples([], [], 0))
            else:
                with _gc_paused(self.pause_gc):
                    end = self._loop(plan, program, monitor, sink)
                delivered = getattr(self.device.stimulator, "frequency_hz", None)
                if isinstance(delivered, int | float) and math.isfinite(delivered):
                    end = replace(end, delivered_frequency_hz=float(delivered))
        except BaseException:
            self._stop_stimulator(plan.run_id)
            raise
        failure = self._stop_stimulator(plan.run_id)
        if failure is not None:
            end = replace(end, status="stopped", stop_cause=failure.value,
                          stop_t_s=end.stop_t_s if end.stop_t_s is not None
                          else plan.duration_s)
        return end

    def _stop_stimulator(self, run_id: int) -> StopCause | None:
        """PW 0 and the driver's stop; the cause its failure means, None when it stopped."""
        try:
            self.stimulator.stop()
        except Exception as exc:
            log.error("run %s: the stimulator's stop failed: %s", run_id, exc)
            return stop_cause_of(exc, StopCause.STOP_UNCONFIRMED)
        return None

    def _loop(self, plan: RunPlan, program: RunProgram, monitor: SafetyMonitor,
              sink: SampleSink) -> RunEnd:
        ts = program.ts_s
        n = min(n_samples(program), round(plan.duration_s / ts))
        rest = plan.resting_angle_deg
        clock, stim, read = self.clock, self.stimulator, self.device.goniometer.read_angle_deg
        reading_age: Callable[[], float | None] | None = getattr(
            self.device.goniometer, "reading_age_s", None)
        extras = _extras_of(program)
        is_done: Callable[[], bool] = (
            (lambda: program.done) if isinstance(program, RhoTestSequence) else (lambda: False))
        hook = self.on_sample
        compute_s: list[float] = []
        late_s: list[float] = []
        missed_total = 0
        n_recorded = 0
        cause: StopCause | None = None
        t = 0.0
        stall: Stall | None = None
        probe = KernelProbe() if self.probe_kernel else None
        probe_every = max(1, round(PROBE_EVERY_S / ts))
        # the last two samples: the older one starts a window that holds the commanding tick
        older: ThreadCounters | None = probe.sample() if probe else None
        newer = older
        # clock stamps of the tick that commanded the last PW (the hold rule counts from it)
        t_pw = t_sunk = t_hooked = t_end = 0.0
        try:
            t0 = clock.now()
            k = 0
            while k < n:
                t = k * ts
                deadline = t0 + t
                clock.sleep_until(deadline)
                woke = clock.now()
                c0 = time.perf_counter()
                ref = 0.0
                try:
                    # the reference of this instant, also for the sample that records a stop
                    # (a stopped run's reference does not drop to 0 at its end)
                    ref = program.reference_deg(t)
                    t_ref = clock.now()
                    raw = read()
                    t_read = clock.now()
                    angle = None if raw is None else raw - rest
                    age = reading_age() if reading_age else None
                    t_check = clock.now()
                    cause = monitor.check(t, angle, now_s=t_check, angle_age_s=age)
                    if cause is None and angle is not None:  # check() rejects a missing angle
                        cause = monitor.check_tracking(t, ts, ref, angle)
                    if cause is not None or angle is None:
                        cause = cause or StopCause.ANGLE_MISSING
                        stim.set_pw_us(0.0)  # PW 0 in this very tick; stop() follows in execute
                        if angle is not None and math.isfinite(angle):
                            sink.add(t, ref, angle, 0.0, extras())
                            n_recorded += 1
                        if cause is StopCause.DEADLINE_MISSED:
                            kernel = (probe.sample().minus(older)
                                      if probe is not None and older is not None else None)
                            stall = Stall.from_stamps(
                                self.config.max_pw_hold_s, deadline, t_pw, t_sunk, t_hooked,
                                t_end, woke, t_ref, t_read, t_check, kernel)
                        break
                    pw = stim.set_pw_us(program.tick(t, angle))
                    t_pw = clock.now()
                    monitor.note_pw(t_pw)
                    sink.add(t, ref, angle, pw, extras())
                    n_recorded += 1
                    t_sunk = clock.now()
                    if hook is not None:
                        hook(t, ref, angle, pw)
                    t_hooked = clock.now()
                except Exception as exc:
                    cause = stop_cause_of(exc)
                    if cause is StopCause.BRIDGE_ERROR:
                        log.exception("run %s: error in tick at t=%.3f s", plan.run_id, t)
                    else:  # a device's own report (electrode, lost stimulator): no traceback
                        log.error("run %s: %s at t=%.3f s: %s", plan.run_id, cause.value, t,
                                  exc)
                    stim.set_pw_us(0.0)
                    break
                compute_s.append(time.perf_counter() - c0)
                late_s.append(woke - deadline)
                if is_done():
                    break
                end = clock.now()
                slot = math.floor((end - t0) / ts + 1e-9)
                missed = max(0, slot - k)
                missed_total += missed  # reported (timing), not a stop cause by itself
                if probe is not None and k // probe_every != max(k + 1, slot) // probe_every:
                    older, newer = newer, probe.sample()
                k = max(k + 1, slot)
                t_end = clock.now()
        finally:  # the probe holds open files: closed on any way out
            if probe is not None:
                probe.close()
        latency = None
        if cause in (StopCause.BROWSER_STOP, StopCause.BRIDGE_SHUTDOWN) and self.signal.received_at:
            latency = time.monotonic() - self.signal.received_at
        if cause is None and isinstance(program, RhoTestSequence) and not program.done:
            program.time_is_up(n * ts)
            if not program.done:  # the rho search did not fit the plan
                cause, t = StopCause.DURATION_LIMIT, n * ts
        timing = TimingStats.from_samples(compute_s, late_s, missed_total)
        rho = program.result() if isinstance(program, RhoTestSequence) else None
        if cause is not None:
            log.warning("run %s stopped at t=%.3f s: %s%s", plan.run_id, t, cause.value,
                        f" ({stall.describe()})" if stall else "")
        return RunEnd(
            run_id=plan.run_id, status="stopped" if cause else "completed",
            stop_cause=cause.value if cause else None, stop_t_s=t if cause else None,
            n_samples=n_recorded, timing=timing, rho_result=rho, stop_latency_s=latency,
            stall=stall)


def stop_cause_of(exc: BaseException,
                  default: StopCause = StopCause.BRIDGE_ERROR) -> StopCause:
    """The stop cause a driver's exception names (its ``stop_cause`` attribute), else
    ``default``."""
    cause = getattr(exc, "stop_cause", None)
    try:
        return StopCause(cause) if cause is not None else default
    except ValueError:
        return default


@contextmanager
def _gc_paused(enabled: bool) -> Iterator[None]:
    """Collect now, then keep the cyclic collector off until the block ends."""
    if not enabled or not gc.isenabled():
        yield
        return
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        gc.enable()


def _extras_of(program: RunProgram) -> Callable[[], dict[str, float]]:
    """Extra columns of a program's samples: u_us for RISE runs, step for rho tests."""
    if isinstance(program, ControlledRun):
        controller = program.controller
        return lambda: {"u_us": controller.last_u_us}
    if isinstance(program, RhoTestSequence):
        return program.extras
    return dict
