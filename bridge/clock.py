"""Clocks for the real-time runner: the real monotonic clock and a simulated one for tests.

The runner schedules every sample at an absolute deadline ``t0 + k ts`` and sleeps until it
(:meth:`Clock.sleep_until`), so sleeping errors never accumulate. :class:`SimulatedClock` never
sleeps: time jumps to the deadline, and a :class:`~bridge.drivers.SimulatedDevice` on the same
clock advances its virtual knee by the same amount, so a 60 s run takes a fraction of a second.
"""

from __future__ import annotations

import math
import time
from typing import Protocol


class Clock(Protocol):
    """Source of run time (s) that can wait for an absolute deadline."""

    def now(self) -> float:
        """Current time (s) on a monotonic scale."""
        ...

    def sleep_until(self, deadline_s: float) -> None:
        """Return at (or as soon as possible after) ``deadline_s``; at once if it has passed."""
        ...


class MonotonicClock:
    """The real clock: :func:`time.monotonic`, sleeping to absolute deadlines."""

    def now(self) -> float:
        """``time.monotonic()`` (s)."""
        return time.monotonic()

    def sleep_until(self, deadline_s: float) -> None:
        """Sleep until ``deadline_s`` (the kernel wakes us typically 50-100 us late)."""
        remaining = deadline_s - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)


class SimulatedClock:
    """A clock whose time only moves when someone waits or calls :meth:`advance`.

    Parameters
    ----------
    start_s : initial time (s).

    Notes
    -----
    A test makes a tick late (a slow sensor, a stalled loop) by calling :meth:`advance` from
    inside a driver: the runner then sees the same lateness it would see on the real clock.
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = float(start_s)

    def now(self) -> float:
        """Simulated time (s)."""
        return self._now_s

    def sleep_until(self, deadline_s: float) -> None:
        """Jump to ``deadline_s`` unless time is already past it."""
        if deadline_s > self._now_s:
            self._now_s = float(deadline_s)

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` seconds pass at once (``dt_s >= 0``)."""
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"dt_s must be a finite number >= 0, got {dt_s!r}")
        self._now_s += float(dt_s)
