"""The discrete RISE control law of SPEC section 3, scalar and batched.

Angles are in rad inside the law; the control output is a pulse width in us. One function,
:func:`rise_law`, holds the arithmetic; the scalar :class:`RiseController` (run by the bridge at
200 Hz), the batched :class:`RiseControllerBatch` (many gain sets at once, for the tuner) and the
compiled closed-loop simulator all call it, so they cannot drift apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import numpy.typing as npt

from nmes import paper

STIMULATOR_PW_LIMIT_US = 400.0
"""Largest pulse width the stimulator delivers (us); no upper bound may exceed it."""

DEFAULT_TS_S = paper.CONTROL_TS_S
DEFAULT_TAU_S = 0.02
"""Derivative filter time constant (s): unpublished in the paper; SPEC allows 0.01-0.05."""

FloatArray = npt.NDArray[np.float64]
T = TypeVar("T", float, FloatArray)


def rise_law(
    e1: T, e1_prev: T, d_prev: T, v_prev: T, e2_0: T,
    alpha1: T, alpha2: T, ks: T, beta: T, ts_s: float, tau_s: float,
) -> tuple[T, T, T, T]:
    """Advance the RISE law by one sample (SPEC section 3, steps 2-5).

    Works elementwise on floats and on numpy arrays, and compiles under numba, so every
    controller and simulator of the project evaluates exactly these operations in this order.

    Parameters
    ----------
    e1, e1_prev : tracking error theta_d - theta now and one sample before (rad).
    d_prev : filtered derivative of e1 at the previous sample (rad/s).
    v_prev : integral term at the previous sample (us).
    e2_0 : filtered error e2 of the first sample of the run (rad).
    alpha1, alpha2, ks, beta : the four positive RISE gains.
    ts_s, tau_s : sample time and derivative filter time constant (s).

    Returns
    -------
    d, e2, v, u : filtered derivative, filtered error, integral term and control signal (us).
    """
    d = (tau_s * d_prev + e1 - e1_prev) / (tau_s + ts_s)
    e2 = d + alpha1 * e1
    v = v_prev + ts_s * ((ks + 1.0) * alpha2 * e2 + beta * np.sign(e2))
    u = (ks + 1.0) * (e2 - e2_0) + v
    return d, e2, v, u


def deliver_pw(pw0_us: float, u: T, pw_upper_us: float) -> T:
    """Round PW0 + u to the stimulator's 1 us resolution and saturate it to [0, pw_upper_us].

    The result is the integer PW the stimulator delivers, never above ``pw_upper_us``.
    """
    return np.clip(np.rint(pw0_us + u), 0.0, math.floor(pw_upper_us))


@dataclass(frozen=True)
class RiseGains:
    """The four RISE gains (alpha1; alpha2; ks; beta), as written in the paper."""

    alpha1: float
    alpha2: float
    ks: float
    beta: float

    def __post_init__(self) -> None:
        for name in ("alpha1", "alpha2", "ks", "beta"):
            check_gain(name, getattr(self, name))

    def as_tuple(self) -> tuple[float, float, float, float]:
        """Return ``(alpha1, alpha2, ks, beta)``."""
        return (self.alpha1, self.alpha2, self.ks, self.beta)


def check_gain(name: str, value: float) -> None:
    """Raise ``ValueError`` unless ``value`` is a finite, strictly positive gain."""
    if not (isinstance(value, int | float | np.floating) and math.isfinite(value) and value > 0):
        raise ValueError(f"RISE gain {name} must be a finite number > 0, got {value!r}")


def check_bounds(pw0_us: float, pw_upper_us: float, ts_s: float, tau_s: float) -> None:
    """Raise ``ValueError`` unless the PW bounds and time constants are usable."""
    if not (math.isfinite(pw_upper_us) and 0 < pw_upper_us <= STIMULATOR_PW_LIMIT_US):
        raise ValueError(
            f"pw_upper_us must be in (0, {STIMULATOR_PW_LIMIT_US:g}] us, got {pw_upper_us!r}"
        )
    if not (math.isfinite(pw0_us) and 0 <= pw0_us <= pw_upper_us):
        raise ValueError(f"pw0_us must be in [0, pw_upper_us={pw_upper_us:g}] us, got {pw0_us!r}")
    if not (math.isfinite(ts_s) and ts_s > 0):
        raise ValueError(f"ts_s must be a finite number > 0, got {ts_s!r}")
    if not (math.isfinite(tau_s) and tau_s >= 0):
        raise ValueError(f"tau_s must be a finite number >= 0, got {tau_s!r}")


class RiseController:
    """Real-time RISE controller: one gain set, one sample per :meth:`step` call.

    Parameters
    ----------
    alpha1, alpha2, ks, beta : RISE gains, all finite and > 0.
    pw0_us : initial pulse width PW0 (us), rho_min in the protocol.
    pw_upper_us : saturation of the control signal (us), at most the stimulator limit.
    ts_s : sample time (s); 0.005 in the protocol.
    tau_s : derivative filter time constant (s); 0 gives a plain backward difference.
    anti_windup : when True the integral term v stops integrating while the PW is saturated
        in the direction that would deepen the saturation (conditional integration). Off by
        default to stay faithful to the paper.

    Notes
    -----
    A non-finite reference or angle (or one so large that the law overflows) cannot be controlled:
    :meth:`step` then returns 0 us (no stimulation) and leaves the state untouched. Stopping the
    run is the bridge's decision.
    """

    def __init__(
        self, alpha1: float, alpha2: float, ks: float, beta: float, *,
        pw0_us: float, pw_upper_us: float, ts_s: float = DEFAULT_TS_S,
        tau_s: float = DEFAULT_TAU_S, anti_windup: bool = False,
    ) -> None:
        self.gains = RiseGains(float(alpha1), float(alpha2), float(ks), float(beta))
        check_bounds(pw0_us, pw_upper_us, ts_s, tau_s)
        self.pw0_us = float(pw0_us)
        self.pw_upper_us = float(pw_upper_us)
        self.ts_s = float(ts_s)
        self.tau_s = float(tau_s)
        self.anti_windup = anti_windup
        self.reset()

    def reset(self) -> None:
        """Forget the run: the next :meth:`step` is the first sample k = 0."""
        self._started = False
        self._e1_prev = 0.0
        self._d_prev = 0.0
        self._v_prev = 0.0
        self._e2_0 = 0.0
        self.last_u_us = 0.0

    def step(self, theta_d_rad: float, theta_rad: float) -> float:
        """Take one sample of reference and angle (rad) and return the PW to deliver (us)."""
        e1 = float(theta_d_rad) - float(theta_rad)
        if not math.isfinite(e1):
            return 0.0
        g = self.gains
        # k = 0 has no previous error, so d[0] = 0, and e2[0] is the offset that u subtracts.
        e1_prev, e2_0 = (self._e1_prev, self._e2_0) if self._started else (e1, g.alpha1 * e1)
        with np.errstate(over="ignore", invalid="ignore"):
            d, e2, v, u = rise_law(e1, e1_prev, self._d_prev, self._v_prev, e2_0,
                                   g.alpha1, g.alpha2, g.ks, g.beta, self.ts_s, self.tau_s)
        if not math.isfinite(u):
            return 0.0  # absurd input overflowed the law: deliver nothing, keep the state
        pw = float(deliver_pw(self.pw0_us, float(u), self.pw_upper_us))
        if self.anti_windup and _pushes_into_saturation(self.pw0_us + u, v - self._v_prev,
                                                        self.pw_upper_us):
            v = self._v_prev
            u = (g.ks + 1.0) * (e2 - e2_0) + v
        self._started = True
        self._e1_prev, self._e2_0 = e1, e2_0
        self._d_prev, self._v_prev = float(d), float(v)
        self.last_u_us = float(u)
        return pw


def _pushes_into_saturation(pw_raw_us: float, dv: float, pw_upper_us: float) -> bool:
    return (pw_raw_us > pw_upper_us and dv > 0) or (pw_raw_us < 0 and dv < 0)


class RiseControllerBatch:
    """Many RISE controllers with different gains advanced in lockstep (for the tuner).

    Parameters
    ----------
    gains : array of shape (B, 4), columns alpha1, alpha2, ks, beta.
    pw0_us, pw_upper_us, ts_s, tau_s : as for :class:`RiseController`, shared by the batch.

    Each row follows exactly the arithmetic of :class:`RiseController` without anti-windup.
    """

    def __init__(
        self, gains: npt.ArrayLike, *, pw0_us: float, pw_upper_us: float,
        ts_s: float = DEFAULT_TS_S, tau_s: float = DEFAULT_TAU_S,
    ) -> None:
        g = np.asarray(gains, dtype=np.float64)
        if g.ndim != 2 or g.shape[1] != 4 or g.shape[0] == 0:
            raise ValueError(f"gains must have shape (B, 4) with B >= 1, got {g.shape}")
        if not (np.all(np.isfinite(g)) and np.all(g > 0)):
            raise ValueError("every RISE gain must be a finite number > 0")
        check_bounds(pw0_us, pw_upper_us, ts_s, tau_s)
        self.gains = g
        self.alpha1, self.alpha2, self.ks, self.beta = (g[:, i].copy() for i in range(4))
        self.pw0_us = float(pw0_us)
        self.pw_upper_us = float(pw_upper_us)
        self.ts_s = float(ts_s)
        self.tau_s = float(tau_s)
        self.reset()

    def reset(self) -> None:
        """Forget the run for every row."""
        n = self.gains.shape[0]
        self._started = np.zeros(n, dtype=bool)
        self._all_started = False
        self._e1_prev = np.zeros(n)
        self._d_prev = np.zeros(n)
        self._v_prev = np.zeros(n)
        self._e2_0 = np.zeros(n)

    def step(self, theta_d_rad: float | FloatArray, theta_rad: FloatArray) -> FloatArray:
        """Advance every row by one sample; return the PW of each row (us), shape (B,).

        Rows whose error or control signal is not finite deliver 0 us and keep their state,
        exactly as :meth:`RiseController.step` does.
        """
        with np.errstate(over="ignore", invalid="ignore"):
            e1 = np.asarray(theta_d_rad, dtype=np.float64) - np.asarray(theta_rad,
                                                                        dtype=np.float64)
            if e1.shape != self._v_prev.shape:
                e1 = np.broadcast_to(e1, self._v_prev.shape)
            if self._all_started:  # the common case: no row's first sample, no np.where
                e1_prev, e2_0 = self._e1_prev, self._e2_0
            else:
                e1_prev = np.where(self._started, self._e1_prev, e1)
                e2_0 = np.where(self._started, self._e2_0, self.alpha1 * e1)
            d, _e2, v, u = rise_law(
                e1, e1_prev, self._d_prev, self._v_prev, e2_0,
                self.alpha1, self.alpha2, self.ks, self.beta, self.ts_s, self.tau_s,
            )
            ok = np.isfinite(u)
            if ok.all():  # every row advances: the same values as the masked update below
                pw = deliver_pw(self.pw0_us, u, self.pw_upper_us)
                self._e1_prev, self._e2_0, self._d_prev, self._v_prev = e1, e2_0, d, v
                if not self._all_started:
                    self._started = np.ones_like(self._started)
                    self._all_started = True
                return np.asarray(pw, dtype=np.float64)
            pw = deliver_pw(self.pw0_us, np.where(ok, u, 0.0), self.pw_upper_us)
        self._started = self._started | ok
        self._all_started = bool(self._started.all())
        self._e1_prev = np.where(ok, e1, self._e1_prev)
        self._e2_0 = np.where(ok, e2_0, self._e2_0)
        self._d_prev = np.where(ok, d, self._d_prev)
        self._v_prev = np.where(ok, v, self._v_prev)
        return np.where(ok, pw, 0.0)
