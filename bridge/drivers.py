"""Device drivers: what the runner needs from a stimulator, a goniometer and a stop button.

The runner talks only to the three protocols below, through :class:`Device`. A hardware
adapter (for example a Hasomed RehaStim on ``pysciencemode``) implements them and is handed
to the runner in a :class:`Device`; nothing in the runner or the safety layer changes (see
``docs/bridge.md``). :class:`SimulatedDevice` implements all three on a virtual knee (a
:class:`~nmes.plant.VirtualKnee` or any :class:`~nmes.plant.Plant`) whose time follows the
runner's clock.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from bridge.clock import Clock
from nmes.plant import Plant, VirtualKnee

log = logging.getLogger(__name__)

REST_FAST_FORWARD_S = 1.0
"""Idle gaps longer than this with no stimulation are fast-forwarded with ``VirtualKnee.rest``."""


@runtime_checkable
class Stimulator(Protocol):
    """One stimulation channel on the quadriceps."""

    def set_pw_us(self, pw_us: float) -> None:
        """Deliver pulses of ``pw_us`` microseconds from now on (0 = no stimulation)."""
        ...

    def set_current_ma(self, current_ma: float) -> None:
        """Pulse current amplitude (mA); set before a run, fixed during it."""
        ...

    def set_frequency_hz(self, frequency_hz: float) -> None:
        """Pulse frequency (Hz); set before a run, fixed during it."""
        ...

    def stop(self) -> None:
        """Stop stimulating (the channel's own off command, after PW 0)."""
        ...


@runtime_checkable
class Goniometer(Protocol):
    """Knee angle sensor."""

    def read_angle_deg(self) -> float | None:
        """Latest knee angle (deg, raw: the runner subtracts the resting angle), or None."""
        ...


@runtime_checkable
class StopButton(Protocol):
    """The patient's stop button."""

    def pressed(self) -> bool:
        """True while (or once) the patient has pressed the button."""
        ...


@dataclass
class Device:
    """The hardware of one chair: stimulator, goniometer and the patient's stop button."""

    stimulator: Stimulator
    goniometer: Goniometer
    stop_button: StopButton

    def close(self) -> None:
        """Close each part that has a ``close()`` (serial ports, reader threads), once.

        The stimulator goes last, so it is the last part still able to stop; an error of one
        part is logged and the others are still closed.
        """
        closed: list[object] = []
        for part in (self.stop_button, self.goniometer, self.stimulator):
            close = getattr(part, "close", None)
            if not callable(close) or any(part is done for done in closed):
                continue
            closed.append(part)
            try:
                close()
            except Exception:
                log.exception("closing %s failed", type(part).__name__)


class LatchingStopButton:
    """A stop button that stays pressed once pressed, until :meth:`release`.

    A real button is read through a driver; this one is pressed in software (the simulated
    patient, a keyboard key, a test).
    """

    def __init__(self) -> None:
        self._pressed = False

    def press(self) -> None:
        """The patient presses the button."""
        self._pressed = True

    def release(self) -> None:
        """Re-arm the button before the next run."""
        self._pressed = False

    def pressed(self) -> bool:
        """True once pressed."""
        return self._pressed


def _current_ma(knee: Plant, default: float = math.nan) -> float:
    """The pulse current the knee says it receives (``params.current_ma``), else ``default``."""
    params = getattr(knee, "params", None)
    return float(getattr(params, "current_ma", default))


class SimulatedDevice:
    """Stimulator and goniometer on a virtual knee that lives on the runner's clock.

    Every call first lets the knee catch up with ``clock.now()`` (at the PW commanded before),
    so the knee advances exactly as much time as the clock shows, whether the clock is real
    or simulated. Long idle gaps without stimulation use the knee's fast rest.

    Parameters
    ----------
    knee : the virtual patient (any :class:`~nmes.plant.Plant`; a plant without
        ``params.current_ma`` reports NaN as its current until one is set).
    clock : the runner's clock.
    resting_angle_deg : raw reading of the leg at rest (the runner subtracts the plan's).
    record_commands : keep every PW command as (clock time, pw_us) in :attr:`commands`.
    rest_scale : an idle gap between runs of ``dt`` s rests the knee ``rest_scale * dt`` s
        (1: the wall clock's rest; ``nmes bench clinic`` shortens the clinic's rest and lets
        the knee recover as much as the protocol's rest would).
    """

    def __init__(self, knee: Plant, clock: Clock, *, resting_angle_deg: float = 0.0,
                 record_commands: bool = False, rest_scale: float = 1.0) -> None:
        if not (math.isfinite(rest_scale) and rest_scale > 0):
            raise ValueError(f"rest_scale must be a finite number > 0, got {rest_scale!r}")
        self.knee = knee
        self.clock = clock
        self.resting_angle_deg = float(resting_angle_deg)
        self.rest_scale = float(rest_scale)
        self.current_ma = _current_ma(knee)
        self.frequency_hz = 25.0
        self.stop_count = 0
        self.commands: list[tuple[float, float]] | None = [] if record_commands else None
        self._synced_s = clock.now()

    @classmethod
    def from_preset(cls, condition: str, seed: int, clock: Clock, **kwargs: float | bool,
                    ) -> SimulatedDevice:
        """A simulated device on individual ``seed`` of preset ``condition``."""
        return cls(VirtualKnee.from_preset(condition, seed), clock, **kwargs)  # type: ignore[arg-type]

    def device(self, stop_button: StopButton | None = None) -> Device:
        """This simulator as a :class:`Device` (a latching software stop button by default)."""
        return Device(self, self, stop_button or LatchingStopButton())

    def _sync(self) -> None:
        now = self.clock.now()
        dt = now - self._synced_s
        if dt <= 0:
            return
        self._synced_s = now
        if dt > REST_FAST_FORWARD_S and self.knee.pw_us == 0.0:
            self.knee.rest(dt * self.rest_scale)
        else:
            self.knee.advance(dt)

    def set_pw_us(self, pw_us: float) -> None:
        """Command the PW (the knee clamps to its stimulator limit as a real device would)."""
        self._sync()
        self.knee.set_pw(pw_us)
        if self.commands is not None:
            self.commands.append((self.clock.now(), self.knee.pw_us))

    def set_current_ma(self, current_ma: float) -> None:
        """Set the current of the virtual knee (recruitment follows PW * current)."""
        self._sync()
        self.knee.set_current_ma(current_ma)
        self.current_ma = _current_ma(self.knee, default=current_ma)

    def set_frequency_hz(self, frequency_hz: float) -> None:
        """Record the frequency (the virtual knee models 25 Hz stimulation)."""
        if not (math.isfinite(frequency_hz) and frequency_hz > 0):
            raise ValueError(f"frequency_hz must be a finite number > 0, got {frequency_hz!r}")
        self.frequency_hz = float(frequency_hz)

    def stop(self) -> None:
        """Stimulation off."""
        self._sync()
        self.knee.stop()
        self.stop_count += 1
        if self.commands is not None:
            self.commands.append((self.clock.now(), 0.0))

    def read_angle_deg(self) -> float:
        """Goniometer reading at ``clock.now()`` (raw: resting angle + angle from rest)."""
        self._sync()
        return self.resting_angle_deg + self.knee.read_angle_deg()

    @property
    def pw_us(self) -> float:
        """PW being delivered now (us)."""
        return self.knee.pw_us
