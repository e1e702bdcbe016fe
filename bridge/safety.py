"""Safety rules of SPEC section 8, enforced by the bridge whatever the backend says.

- :class:`GuardedStimulator` sits between the runner and the stimulator driver: every PW is
  clamped to [0, PW_upper] (PW_upper itself never above the stimulator limit), and current and
  frequency are set once when a run is armed and refused while it runs.
- :class:`SafetyMonitor` is asked once per control tick, before the program computes its PW,
  whether the run must stop: patient button, browser stop, angle missing / stale / frozen /
  out of the safe range, the PW held too long without a control update (a stalled loop),
  backend link lost, planned duration reached, and (optionally) tracking lost for 5 s. The
  first cause found stops the run in that tick.

The timing rules follow the physics, not the scheduler (docs/bridge.md, "Timing rules"). A
late tick only matters once the stimulation stops following the knee. A PW change reaches the
knee only through the electromechanical delay (50-100 ms) and the activation's first-order lag
(time constant 0.2-0.4 s; docs/plant.md, SPEC 7): when the loop stalls for ``max_pw_hold_s`` =
100 ms, the muscle has felt at most 1 - exp(-0.1 / 0.2) = 39 % of a correction the controller
would have made at the start of the stall (less once the delay is counted), and the held PW is
never above the run's bound anyway. A longer hold stops the run. An angle older than
``max_angle_age_s`` = 50 ms (the low end of the electromechanical delay) adds as much dead time
to the loop as the muscle itself has, which erodes the loop's phase margin, and stops the run
too. Scheduler jitter of a few ms, even on every tick, stops nothing.
- :func:`check_limits` refuses a plan whose limits are unsafe before anything is stimulated.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

from bridge.drivers import Stimulator, StopButton
from nmes.control import STIMULATOR_PW_LIMIT_US
from nmes.metrics import LOSS_DURATION_S, TRACKING_BAND_DEG


class StopCause(StrEnum):
    """Why a run stopped (the ``stop_cause`` of the finish report)."""

    PATIENT_BUTTON = "patient_button"
    BROWSER_STOP = "browser_stop"
    ANGLE_MISSING = "angle_missing"
    ANGLE_FROZEN = "angle_frozen"
    ANGLE_OUT_OF_RANGE = "angle_out_of_range"
    DEADLINE_MISSED = "deadline_missed"
    """The PW was held longer than ``max_pw_hold_s`` without a control update (stalled loop)."""
    LINK_LOST = "link_lost"
    TRACKING_LOST = "tracking_lost"
    DURATION_LIMIT = "duration_limit"
    BRIDGE_ERROR = "bridge_error"
    ELECTRODE_ERROR = "electrode_error"
    """The stimulator reported an electrode error (an electrode off, a broken lead)."""
    STIMULATOR_LOST = "stimulator_lost"
    """The stimulator stopped answering or its port went away (USB cable, power)."""
    STOP_UNCONFIRMED = "stop_unconfirmed"
    """The stimulator did not confirm the stop: the bridge fell silent so that the device's own
    watchdog ends stimulation (docs/hardware.md, "The stop path")."""
    BRIDGE_RESTART = "bridge_restart"
    BRIDGE_SHUTDOWN = "bridge_shutdown"
    PLAN_REFUSED = "plan_refused"


BACKEND_CAUSES = frozenset({
    "patient_button", "browser_stop", "angle_missing", "angle_frozen", "angle_out_of_range",
    "deadline_missed", "link_lost", "tracking_lost", "duration_limit", "bridge_error"})
"""Causes every backend version knows; the others (the bridge's own, and the device causes
added later) are sent as they are and fall back to bridge_error where a backend answers 422
(:class:`bridge.uploader.Uploader`)."""


MAX_PW_HOLD_LIMIT_S = 0.25
"""No configuration may let a PW stand unchecked longer than the muscle's activation time
constant (0.2-0.4 s): beyond it the knee follows the held PW, not the controller."""


class SafetyError(RuntimeError):
    """An operation the safety rules forbid (e.g. changing the current during a run)."""


class PlanRefusedError(ValueError):
    """A run plan the bridge will not execute; the message says why."""


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the local safety rules (every one configurable, none can be switched off
    except the optional tracking-loss end and, for offline tests, the link rule).

    Attributes
    ----------
    safe_angle_min_deg, safe_angle_max_deg : safe range of the knee angle relative to rest.
    frozen_s : identical readings for this long mean a frozen sensor.
    max_pw_hold_s : the longest time the stimulator may keep a PW without a control update
        (100 ms: module docstring); a longer gap between two PW commands stops the run.
    max_angle_age_s : the oldest goniometer reading a PW may be computed from (50 ms), for
        goniometers that tell the age of their reading (``reading_age_s``).
    link_lost_s : no successful contact with the backend for this long stops the run;
        None disables the rule (offline runs only).
    stop_on_tracking_loss : end a controlled run when |ref - angle| > tracking_band_deg for
        tracking_loss_s in a row, after the leg first tracked (the TEC rule, SPEC s. 6).
    pw_limit_us : the stimulator's largest PW; a plan with a higher upper bound is refused.
    max_current_ma, max_frequency_hz : largest current and frequency a plan may ask for.
    """

    safe_angle_min_deg: float = -30.0
    safe_angle_max_deg: float = 95.0
    frozen_s: float = 1.0
    max_pw_hold_s: float = 0.1
    max_angle_age_s: float = 0.05
    link_lost_s: float | None = 3.0
    stop_on_tracking_loss: bool = False
    tracking_band_deg: float = TRACKING_BAND_DEG
    tracking_loss_s: float = LOSS_DURATION_S
    pw_limit_us: float = STIMULATOR_PW_LIMIT_US
    max_current_ma: float = 130.0
    max_frequency_hz: float = 100.0

    def __post_init__(self) -> None:
        if not self.safe_angle_min_deg < self.safe_angle_max_deg:
            raise ValueError("safe_angle_min_deg must be below safe_angle_max_deg")
        if not (self.frozen_s > 0 and self.tracking_loss_s > 0):
            raise ValueError("frozen_s and tracking_loss_s must be > 0")
        if not (0 < self.max_pw_hold_s <= MAX_PW_HOLD_LIMIT_S
                and 0 < self.max_angle_age_s <= MAX_PW_HOLD_LIMIT_S):
            raise ValueError(f"max_pw_hold_s and max_angle_age_s must be in (0, "
                             f"{MAX_PW_HOLD_LIMIT_S:g}] s (the activation time constant)")
        if self.link_lost_s is not None and not self.link_lost_s > 0:
            raise ValueError("link_lost_s must be > 0 (or None to disable the rule)")
        if not 0 < self.pw_limit_us <= STIMULATOR_PW_LIMIT_US:
            raise ValueError(f"pw_limit_us must be in (0, {STIMULATOR_PW_LIMIT_US:g}] us")


def _finite(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise PlanRefusedError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def check_limits(config: SafetyConfig, *, pw_upper_us: object, current_ma: object,
                 frequency_hz: object, duration_s: object) -> None:
    """Refuse (raise :class:`PlanRefusedError`) unsafe stimulation limits of a plan."""
    pw_upper = _finite("pw_upper_us", pw_upper_us)
    if not 0 < pw_upper <= config.pw_limit_us:
        raise PlanRefusedError(f"pw_upper_us={pw_upper:g} us is outside (0, {config.pw_limit_us:g}]"
                          " (the stimulator limit)")
    current = _finite("current_ma", current_ma)
    if not 0 < current <= config.max_current_ma:
        raise PlanRefusedError(f"current_ma={current:g} is outside "
                               f"(0, {config.max_current_ma:g}] mA")
    frequency = _finite("frequency_hz", frequency_hz)
    if not 0 < frequency <= config.max_frequency_hz:
        raise PlanRefusedError(f"frequency_hz={frequency:g} is outside "
                          f"(0, {config.max_frequency_hz:g}] Hz")
    if not _finite("duration_s", duration_s) > 0:
        raise PlanRefusedError(f"duration_s must be > 0, got {duration_s!r}")


class GuardedStimulator:
    """The only way the runner reaches the stimulator: clamps PW, freezes current and frequency.

    Parameters
    ----------
    driver : the stimulator driver (hardware adapter or simulator).
    """

    def __init__(self, driver: Stimulator) -> None:
        self.driver = driver
        self.pw_upper_us = 0.0
        self.armed = False
        self.last_pw_us = 0.0

    def arm(self, *, pw_upper_us: float, current_ma: float, frequency_hz: float) -> None:
        """Prepare a run: PW 0, then set current and frequency once, fix PW_upper."""
        if not 0 < pw_upper_us <= STIMULATOR_PW_LIMIT_US:
            raise SafetyError(f"pw_upper_us={pw_upper_us!r} outside (0, "
                              f"{STIMULATOR_PW_LIMIT_US:g}]")
        self.set_pw_us(0.0)
        self.driver.set_current_ma(current_ma)
        self.driver.set_frequency_hz(frequency_hz)
        self.pw_upper_us = math.floor(pw_upper_us)
        self.armed = True

    def set_pw_us(self, pw_us: float) -> float:
        """Deliver ``pw_us`` clamped to [0, PW_upper] (0 when not armed or not a number).

        Returns the PW actually commanded (us).
        """
        pw = float(pw_us)
        pw = min(pw, self.pw_upper_us) if (self.armed and pw > 0.0) else 0.0  # NaN -> 0
        self.driver.set_pw_us(pw)
        self.last_pw_us = pw
        return pw

    def set_current_ma(self, current_ma: float) -> None:
        """Refused while a run is armed: the current is fixed for the run."""
        if self.armed:
            raise SafetyError("the current is fixed during a run")
        self.driver.set_current_ma(current_ma)

    def set_frequency_hz(self, frequency_hz: float) -> None:
        """Refused while a run is armed: the frequency is fixed for the run."""
        if self.armed:
            raise SafetyError("the frequency is fixed during a run")
        self.driver.set_frequency_hz(frequency_hz)

    def stop(self) -> None:
        """PW 0 at once, then the driver's own stop; disarms."""
        try:
            self.set_pw_us(0.0)
        finally:
            self.armed = False
            self.pw_upper_us = 0.0
            self.driver.stop()


class StopSignal:
    """Stop requests that arrive from other threads (browser stop, Ctrl-C).

    The first request wins; the runner reads it once per tick.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.cause: StopCause | None = None
        self.received_at: float | None = None
        """``time.monotonic()`` when the request arrived (for latency reports)."""

    def request(self, cause: StopCause) -> None:
        """Ask the running run (and the next ones, until :meth:`clear`) to stop."""
        with self._lock:
            if self.cause is None:
                self.cause = StopCause(cause)
                self.received_at = time.monotonic()

    def clear(self) -> None:
        """Forget a request (before the next run)."""
        with self._lock:
            self.cause = None
            self.received_at = None


class LinkMonitor:
    """Time of the last successful contact with the backend (chunk ack, command poll, heartbeat).

    Parameters
    ----------
    now : the clock to use (``time.monotonic`` by default; a simulated clock's ``now`` in tests).
    """

    def __init__(self, now: Callable[[], float] = time.monotonic) -> None:
        self._now = now
        self.last_contact_s = now()

    def touch(self) -> None:
        """Record a successful contact now."""
        self.last_contact_s = self._now()

    def silence_s(self) -> float:
        """Seconds since the last successful contact."""
        return self._now() - self.last_contact_s


class SafetyMonitor:
    """Per-run checks, asked once per tick in run time ``t_s`` (s from the start of the run).

    Parameters
    ----------
    config : limits.
    duration_s : planned duration; no sample at or after it is taken.
    stop_button, signal, link : the sources of external stops.
    track : apply the tracking-loss rule (controlled runs with ``stop_on_tracking_loss``).
    """

    def __init__(self, config: SafetyConfig, *, duration_s: float, stop_button: StopButton,
                 signal: StopSignal, link: LinkMonitor | None, track: bool) -> None:
        self.config = config
        self.duration_s = duration_s
        self.stop_button = stop_button
        self.signal = signal
        self.link = link if config.link_lost_s is not None else None
        self.track = track and config.stop_on_tracking_loss
        self._last_angle: float | None = None
        self._angle_since_s = 0.0
        self._last_pw_s: float | None = None
        self._tracked = False
        self._outside_since_s: float | None = None

    def check(self, t_s: float, angle_deg: float | None, *, now_s: float | None = None,
              angle_age_s: float | None = None) -> StopCause | None:
        """Stop cause at the sample ``t_s`` with reading ``angle_deg``, or None to go on.

        ``now_s`` is the clock time at which this tick would command its PW (for the hold
        rule); ``angle_age_s`` the age of the reading when the goniometer knows it.
        """
        if self.stop_button.pressed():
            return StopCause.PATIENT_BUTTON
        if self.signal.cause is not None:
            return self.signal.cause
        if t_s >= self.duration_s - 1e-9:
            return StopCause.DURATION_LIMIT
        if self.link is not None and self.link.silence_s() > (self.config.link_lost_s or 0.0):
            return StopCause.LINK_LOST
        if (now_s is not None and self._last_pw_s is not None
                and now_s - self._last_pw_s > self.config.max_pw_hold_s + 1e-9):
            return StopCause.DEADLINE_MISSED
        if angle_age_s is not None and angle_age_s > self.config.max_angle_age_s + 1e-9:
            return StopCause.ANGLE_MISSING  # not fresh: the adapter rule "None when stale"
        return self._check_angle(t_s, angle_deg)

    def note_pw(self, now_s: float) -> None:
        """A PW was commanded at clock time ``now_s`` (the hold rule counts from here)."""
        self._last_pw_s = now_s

    def _check_angle(self, t_s: float, angle_deg: float | None) -> StopCause | None:
        if angle_deg is None or not math.isfinite(angle_deg):
            return StopCause.ANGLE_MISSING
        c = self.config
        if not c.safe_angle_min_deg <= angle_deg <= c.safe_angle_max_deg:
            return StopCause.ANGLE_OUT_OF_RANGE
        if angle_deg != self._last_angle:
            self._last_angle = angle_deg
            self._angle_since_s = t_s
        elif t_s - self._angle_since_s >= c.frozen_s - 1e-9:
            return StopCause.ANGLE_FROZEN
        return None

    def check_tracking(self, t_s: float, ts_s: float, ref_deg: float,
                       angle_deg: float) -> StopCause | None:
        """The TEC rule online: lost once outside the band for ``tracking_loss_s`` in a row."""
        if not self.track:
            return None
        if abs(ref_deg - angle_deg) <= self.config.tracking_band_deg:
            self._tracked = True
            self._outside_since_s = None
            return None
        if not self._tracked:
            return None
        if self._outside_since_s is None:
            self._outside_since_s = t_s
        if t_s + ts_s - self._outside_since_s >= self.config.tracking_loss_s - 1e-9:
            return StopCause.TRACKING_LOST
        return None
