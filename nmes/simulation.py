"""Closed-loop simulation of the RISE controller on a NARX model, for tuning (SPEC 5.1).

Timing. The controller runs at ``ts_s`` (0.005 s), the model at its own ``model.ts_s`` (0.02 s),
which must be a whole number R of controller ticks (R = 4). Model instant j coincides with
controller tick R j. Between model instants the controller reads the last model angle (a
zero-order hold, as a goniometer sampled at the model's rate would give), and the model's
PW regressor PW(j) is **the PW delivered at controller tick R j**, the first tick of the model
interval [j, j + 1): that is the sample a controlled run recorded at 0.005 s contains when
``nmes.identification`` resamples it to the model's Ts by point sampling, so the model sees in
simulation the same kind of PW it was trained on. The PWs of ticks R j + 1 .. R j + R - 1 do not
reach the model. The run starts at rest: theta(0) = 0 and every PW and angle lag is 0. A model
with a time input (``NarxMlp.time_input``) predicting theta(j) gets t = j ``model.ts_s``, the
run time of model instant j, as in ``NarxMlp.free_run``.

Two paths compute the same loop:

- the **reference path** (``fast=False``) advances :class:`nmes.control.RiseControllerBatch`
  (the same :func:`nmes.control.rise_law` and :func:`nmes.control.deliver_pw` as the bridge's
  real-time controller) and :meth:`nmes.narx.NarxMlp.predict`, in float64. Its trajectory equals
  a scalar :class:`~nmes.control.RiseController` driving the model tick by tick. An ensemble's
  members run in one pass (:func:`simulate_closed_loop_models`: one controller batch of all
  members' rows, each member predicting its own), to the bit what one call per member gives.
- the **fast path** (``fast=True``) is a numba kernel, parallel over candidate gain sets, that
  compiles the same ``rise_law`` and ``deliver_pw`` but steps the model in float32 with a
  rational tanh. The sign term amplifies rounding, so its costs differ from the reference path's
  by a fraction of a percent (:data:`FAST_COST_RTOL` bounds what the tests accept); the tuner
  ranks with it and re-simulates what it shows on the reference path.

A model whose angle leaves [-:data:`DIVERGED_DEG`, :data:`DIVERGED_DEG`] or turns non-finite
has diverged: from that model instant on the row's angle is NaN and its PW 0 us (the
controller delivers nothing for an angle it cannot read), and its cost is
:data:`UNSTABLE_COST`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
import numpy.typing as npt
from numba import types
from numba.extending import overload

from nmes.control import (
    DEFAULT_TAU_S,
    DEFAULT_TS_S,
    RiseControllerBatch,
    check_bounds,
    deliver_pw,
    rise_law,
)
from nmes.metrics import TRACKING_BAND_DEG
from nmes.narx import NarxMlp
from nmes.references import (
    TRANSIENT_S,
    Condition,
    Reference,
    reference_deg,
    run_duration_s,
    time_grid_s,
)

FloatArray = npt.NDArray[np.float64]

DIVERGED_DEG = 180.0
"""A model angle beyond +-180 deg (half a turn of the knee) means the simulation diverged."""
UNSTABLE_COST = 1.0e4
"""Cost of a run whose model diverged or turned non-finite (finite, so optimisers can rank it)."""
NON_TRACKING_COST = 1.0e3
"""Added to the cost of a run that never came within the tracking band (TEC "NC")."""
FAST_COST_RTOL = 0.01
"""Relative difference of costs, fast vs reference path, that the tests accept (SPEC: ~0.3%)."""

_DEG2RAD = math.pi / 180.0


@dataclass(frozen=True)
class ClosedLoopResult:
    """Trajectories of B closed-loop runs on one reference.

    Attributes
    ----------
    t_s : (N,) controller instants (s).
    ref_deg : (N,) reference (deg).
    angle_deg : (B, N) model angle the controller read at each tick (deg); NaN once diverged.
    pw_us : (B, N) PW delivered at each tick (us).
    gains : (B, 4) the gain sets (alpha1, alpha2, ks, beta).
    fast : whether the fast path produced the result.
    """

    t_s: FloatArray
    ref_deg: FloatArray
    angle_deg: FloatArray
    pw_us: FloatArray
    gains: FloatArray
    fast: bool


@dataclass(frozen=True)
class CostBreakdown:
    """Tuning objective per run (SPEC 5): J = RMSE over the run + RMSE over the transient.

    Attributes
    ----------
    cost : (B,) J in deg, or the penalised value for unstable / non-tracking runs.
    rmse_deg, transient_rmse_deg : (B,) the two terms (NaN for unstable runs).
    unstable : (B,) the model diverged or turned non-finite.
    tracking : (B,) the angle came within the tracking band at least once (TEC is not "NC").
    """

    cost: FloatArray
    rmse_deg: FloatArray
    transient_rmse_deg: FloatArray
    unstable: npt.NDArray[np.bool_]
    tracking: npt.NDArray[np.bool_]


def reference_trajectory(
    reference: Reference | str, condition: Condition | str = Condition.HEALTHY,
    *, ts_s: float = DEFAULT_TS_S, duration_s: float | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Controller instants and the named reference on them (deg), for the condition's run."""
    duration = run_duration_s(condition) if duration_s is None else float(duration_s)
    t = time_grid_s(duration, ts_s)
    return t, reference_deg(reference, t, condition)


def model_ratio(model: NarxMlp, ts_s: float) -> int:
    """Number of controller ticks per model sample; raises unless it is a whole number >= 1."""
    ratio = model.ts_s / ts_s
    r = round(ratio)
    if r < 1 or abs(ratio - r) > 1e-6 * r:
        raise ValueError(f"the model's Ts ({model.ts_s:g} s) must be a whole multiple of the "
                         f"controller's Ts ({ts_s:g} s)")
    return r


def simulate_closed_loop(
    model: NarxMlp, gains: npt.ArrayLike, reference: npt.ArrayLike | Reference | str,
    condition: Condition | str = Condition.HEALTHY, *, pw0_us: float, pw_upper_us: float,
    ts_s: float = DEFAULT_TS_S, tau_s: float = DEFAULT_TAU_S, duration_s: float | None = None,
    fast: bool = False,
) -> ClosedLoopResult:
    """Simulate RISE control of ``model`` for each row of ``gains`` (see the module notes).

    Parameters
    ----------
    model : the patient's NARX model (angle in deg, PW in us).
    gains : (B, 4) or (4,) gain sets, columns alpha1, alpha2, ks, beta, all > 0.
    reference : a reference name ("sine", "step"), or the reference itself in deg, one value
        per controller tick.
    condition : patient condition of a named reference (step height, run length).
    pw0_us, pw_upper_us : initial PW (rho_min) and saturation of the PW (us).
    ts_s, tau_s : controller sample time and derivative filter constant (s).
    duration_s : run length for a named reference (default: the condition's, 60 s or 30 s).
    fast : use the compiled float32 kernel instead of the float64 reference path.

    Returns
    -------
    ClosedLoopResult with trajectories at the controller's rate.
    """
    if not fast:
        return simulate_closed_loop_models([model], gains, reference, condition, pw0_us=pw0_us,
                                           pw_upper_us=pw_upper_us, ts_s=ts_s, tau_s=tau_s,
                                           duration_s=duration_s)[0]
    g, t, ref = _checked_run(gains, reference, condition, pw0_us, pw_upper_us, ts_s, tau_s,
                             duration_s)
    angle, pw = _simulate_fast(model, g, ref, float(pw0_us), float(pw_upper_us), float(ts_s),
                               float(tau_s), model_ratio(model, ts_s))
    return ClosedLoopResult(t, ref, angle, pw, g, fast)


def _checked_run(
    gains: npt.ArrayLike, reference: npt.ArrayLike | Reference | str, condition: Condition | str,
    pw0_us: float, pw_upper_us: float, ts_s: float, tau_s: float, duration_s: float | None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The checked gains (B, 4), the tick times and the reference (deg) of one simulation."""
    g = _check_gains(gains)
    check_bounds(pw0_us, pw_upper_us, ts_s, tau_s)
    if isinstance(reference, str):
        t, ref = reference_trajectory(reference, condition, ts_s=ts_s, duration_s=duration_s)
    else:
        ref = np.asarray(reference, dtype=np.float64)
        if ref.ndim != 1 or ref.size == 0 or not np.all(np.isfinite(ref)):
            raise ValueError("a reference array must be a non-empty 1-D array of finite degrees")
        t = np.arange(ref.size, dtype=np.float64) * ts_s
    return g, t, ref


def _check_gains(gains: npt.ArrayLike) -> FloatArray:
    g = np.atleast_2d(np.asarray(gains, dtype=np.float64))
    if g.ndim != 2 or g.shape[1] != 4 or g.shape[0] == 0:
        raise ValueError(f"gains must have shape (B, 4) with B >= 1, got {g.shape}")
    if not (np.all(np.isfinite(g)) and np.all(g > 0)):
        raise ValueError("every RISE gain must be a finite number > 0")
    return g


def _simulate_reference_models(
    models: Sequence[NarxMlp], gains: FloatArray, ref_deg: FloatArray, pw0_us: float,
    pw_upper_us: float, ts_s: float, tau_s: float, ratio: int,
) -> list[tuple[FloatArray, FloatArray]]:
    """The reference path of the same gain sets on K models at once (same Ts).

    One controller batch holds the K x B rows (model k's rows are block k), so the law's
    per-tick numpy calls are paid once per tick, not K times; each model predicts its own
    block from its own regressors. Elementwise float64 arithmetic does not depend on the
    batch, so every block equals that model's run alone, to the bit.
    """
    b, n, k_models = gains.shape[0], ref_deg.size, len(models)
    ctrl = RiseControllerBatch(np.tile(gains, (k_models, 1)), pw0_us=pw0_us,
                               pw_upper_us=pw_upper_us, ts_s=ts_s, tau_s=tau_s)
    ref_rad = np.deg2rad(ref_deg)
    # Regressor columns: PW(j-1) .. PW(j-m), then theta(j-1) .. theta(j-n); at rest, all 0;
    # then the run time of instant j for a model with a time input.
    xs = [np.zeros((b, model.n_inputs)) for model in models]
    theta = np.zeros(k_models * b)
    angle = np.empty((k_models * b, n))
    pw_out = np.empty((k_models * b, n))
    with np.errstate(all="ignore"):
        for k in range(n):
            at_model_instant = k % ratio == 0
            if at_model_instant and k > 0:
                # x holds PW(j-1..) and theta(j-1..): predict theta(j)
                for i, (model, x) in enumerate(zip(models, xs, strict=True)):
                    if model.time_input:
                        x[:, -1] = (k // ratio) * model.ts_s
                    theta[i * b:(i + 1) * b] = model.predict(x)
                theta[~(np.abs(theta) <= DIVERGED_DEG)] = np.nan
            angle[:, k] = theta
            pw = ctrl.step(ref_rad[k], np.deg2rad(theta))
            pw_out[:, k] = pw
            if at_model_instant:
                # Shift in the regressors of the next model step: PW(j) and theta(j).
                for i, (model, x) in enumerate(zip(models, xs, strict=True)):
                    m, n_lag = model.pw_lags, model.pw_lags + model.angle_lags
                    x[:, 1:m] = x[:, 0:m - 1]
                    x[:, 0] = pw[i * b:(i + 1) * b]
                    x[:, m + 1:n_lag] = x[:, m:n_lag - 1]
                    x[:, m] = theta[i * b:(i + 1) * b]
    return [(angle[i * b:(i + 1) * b], pw_out[i * b:(i + 1) * b]) for i in range(k_models)]


def simulate_closed_loop_models(
    models: Sequence[NarxMlp], gains: npt.ArrayLike,
    reference: npt.ArrayLike | Reference | str,
    condition: Condition | str = Condition.HEALTHY, *, pw0_us: float, pw_upper_us: float,
    ts_s: float = DEFAULT_TS_S, tau_s: float = DEFAULT_TAU_S, duration_s: float | None = None,
) -> list[ClosedLoopResult]:
    """:func:`simulate_closed_loop` on the reference path for each of ``models`` (an ensemble):
    the same results as one call per model, in one pass over the run's ticks.

    Models of different sample times are run apart (one pass per sample time).
    """
    if not models:
        raise ValueError("simulate_closed_loop_models needs at least one model")
    g, t, ref = _checked_run(gains, reference, condition, pw0_us, pw_upper_us, ts_s, tau_s,
                             duration_s)
    ratios = [model_ratio(m, ts_s) for m in models]
    out: dict[int, tuple[FloatArray, FloatArray]] = {}
    for ratio in dict.fromkeys(ratios):
        idx = [i for i, r in enumerate(ratios) if r == ratio]
        runs = _simulate_reference_models([models[i] for i in idx], g, ref, float(pw0_us),
                                          float(pw_upper_us), float(ts_s), float(tau_s), ratio)
        out.update(zip(idx, runs, strict=True))
    return [ClosedLoopResult(t, ref, out[i][0], out[i][1], g, False) for i in range(len(models))]


# --- fast path -------------------------------------------------------------------------------

@overload(np.clip)
def _clip_scalar(a, a_min, a_max, out=None):  # type: ignore[no-untyped-def]
    """np.clip on scalars for numba (numba only ships the array version), numpy's semantics."""
    if not all(isinstance(v, types.Number) for v in (a, a_min, a_max)):
        return None

    def impl(a, a_min, a_max, out=None):  # type: ignore[no-untyped-def]
        x = a
        if x < a_min:
            x = a_min
        if x > a_max:
            x = a_max
        return x
    return impl


# The very functions the controllers call, compiled: the kernel does not re-type the law.
_rise_law_nb: Any = numba.njit(cache=True)(rise_law)
_deliver_pw_nb: Any = numba.njit(cache=True)(deliver_pw)

# No 'nnan'/'ninf': the kernel tests for divergence and must see NaN and inf honestly.
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


@numba.njit(inline="always", fastmath=_FASTMATH, cache=True)
def _tanh_f32(x: Any) -> Any:  # pragma: no cover - compiled
    # Rational minimax approximation of tanh on [-9, 9] (as in Eigen's float32 tanh);
    # absolute error < 1e-6 after clamping, vectorises where libm's tanh does not.
    x = min(max(x, np.float32(-7.90531110763549805)), np.float32(7.90531110763549805))
    x2 = x * x
    p = np.float32(-2.76076847742355e-16)
    p = p * x2 + np.float32(2.00018790482477e-13)
    p = p * x2 + np.float32(-8.60467152213735e-11)
    p = p * x2 + np.float32(5.12229709037114e-08)
    p = p * x2 + np.float32(1.48572235717979e-05)
    p = p * x2 + np.float32(6.37261928875436e-04)
    p = p * x2 + np.float32(4.89352455891786e-03)
    q = np.float32(1.19825839466702e-06)
    q = q * x2 + np.float32(1.18534705686654e-04)
    q = q * x2 + np.float32(2.26843463243900e-03)
    q = q * x2 + np.float32(4.89352518554385e-03)
    return x * p / q


@numba.njit(parallel=True, fastmath=_FASTMATH, error_model="numpy", cache=True)
def _fast_kernel(  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    gains, ref_rad, pw0_us, pw_upper_us, ts_s, tau_s, ratio, pw_lags,
    w1t, b1, w2, b2, x_mean, x_inv_std, y_mean, y_std, residual, exact_tanh, diverged_deg,
    time_input, model_ts_s, angle_out, pw_out,
):
    n_rows = gains.shape[0]
    n_ticks = ref_rad.shape[0]
    n_in, hidden = w1t.shape
    n_lag = n_in - 1 if time_input else n_in
    for row in numba.prange(n_rows):
        a1, a2, ks, beta = gains[row, 0], gains[row, 1], gains[row, 2], gains[row, 3]
        x = np.zeros(n_in, dtype=w1t.dtype)
        z = np.empty(n_in, dtype=w1t.dtype)
        pre = np.empty(hidden, dtype=w1t.dtype)
        theta = 0.0
        e1_prev = 0.0
        d_prev = 0.0
        v_prev = 0.0
        e2_0 = 0.0
        alive = True
        for k in range(n_ticks):
            at_model_instant = k % ratio == 0
            if at_model_instant and k > 0 and alive:
                if time_input:
                    x[n_in - 1] = (k // ratio) * model_ts_s
                for i in range(n_in):
                    z[i] = (x[i] - x_mean[i]) * x_inv_std[i]
                for h in range(hidden):
                    pre[h] = b1[h]
                for i in range(n_in):
                    zi = z[i]
                    for h in range(hidden):
                        pre[h] += w1t[i, h] * zi
                acc = 0.0
                if exact_tanh:
                    for h in range(hidden):
                        acc += w2[h] * math.tanh(pre[h])
                else:
                    for h in range(hidden):
                        acc += w2[h] * _tanh_f32(pre[h])
                theta = (float(acc) + b2) * y_std + y_mean
                if residual:
                    theta += float(x[pw_lags])
                if not abs(theta) <= diverged_deg:
                    alive = False
            if not alive:
                angle_out[row, k] = np.nan
                pw_out[row, k] = 0.0
                continue
            e1 = ref_rad[k] - theta * (math.pi / 180.0)
            if k == 0:
                e1_prev = e1
                e2_0 = a1 * e1
            d, _e2, v, u = _rise_law_nb(e1, e1_prev, d_prev, v_prev, e2_0, a1, a2, ks, beta,
                                        ts_s, tau_s)
            pw = _deliver_pw_nb(pw0_us, u, pw_upper_us)
            e1_prev, d_prev, v_prev = e1, d, v
            angle_out[row, k] = theta
            pw_out[row, k] = pw
            if at_model_instant:
                for i in range(pw_lags - 1, 0, -1):
                    x[i] = x[i - 1]
                x[0] = pw
                for i in range(n_lag - 1, pw_lags, -1):
                    x[i] = x[i - 1]
                x[pw_lags] = theta


FAST_MODEL_TOL_DEG = 1e-3
"""Largest one-step error (deg) of the float32 model the fast path accepts; else float64."""


@dataclass(frozen=True)
class _KernelModel:
    """A NarxMlp's arrays laid out for the kernel (weights float32 or float64)."""

    w1t: npt.NDArray[np.floating[Any]]
    b1: npt.NDArray[np.floating[Any]]
    w2: npt.NDArray[np.floating[Any]]
    b2: float
    x_mean: npt.NDArray[np.floating[Any]]
    x_inv_std: npt.NDArray[np.floating[Any]]
    y_mean: float
    y_std: float
    residual: bool
    exact_tanh: bool


def _kernel_model(model: NarxMlp, dtype: type[np.floating[Any]]) -> _KernelModel:
    return _KernelModel(
        w1t=np.ascontiguousarray(model.w1.T, dtype=dtype), b1=model.b1.astype(dtype),
        w2=model.w2.astype(dtype), b2=float(model.b2), x_mean=model.x_mean.astype(dtype),
        x_inv_std=(1.0 / model.x_std).astype(dtype), y_mean=float(model.y_mean),
        y_std=float(model.y_std), residual=bool(model.residual),
        exact_tanh=dtype is np.float64,
    )


def float32_error_deg(model: NarxMlp, n_probe: int = 256) -> float:
    """Largest one-step prediction error (deg) of the model evaluated in float32.

    Probed on regressors drawn around the training data (mean +- 2 std). A network whose
    output is a large sum of cancelling terms (e.g. a least-squares fit of many tanh units)
    loses its accuracy in float32; the fast path then steps it in float64.
    """
    rng = np.random.default_rng(0)
    x = model.x_mean + model.x_std * rng.uniform(-2.0, 2.0, (n_probe, model.n_inputs))
    f32 = np.float32
    z = ((x.astype(f32) - model.x_mean.astype(f32)) * (1.0 / model.x_std).astype(f32))
    h = np.tanh(z @ model.w1.T.astype(f32) + model.b1.astype(f32))
    # float32 tanh of numpy and the kernel's rational tanh differ by ~3e-7: allow for it
    h = h + f32(3e-7) * np.sign(model.w2).astype(f32)
    y = (h @ model.w2.astype(f32)).astype(np.float64)
    exact = np.tanh(((x - model.x_mean) / model.x_std) @ model.w1.T + model.b1) @ model.w2
    return float(np.max(np.abs(y - exact)) * abs(model.y_std))


def fast_precision(model: NarxMlp) -> str:
    """"float32" if the fast path may step ``model`` in float32, else "float64"."""
    return "float32" if float32_error_deg(model) <= FAST_MODEL_TOL_DEG else "float64"


def _simulate_fast(
    model: NarxMlp, gains: FloatArray, ref_deg: FloatArray, pw0_us: float, pw_upper_us: float,
    ts_s: float, tau_s: float, ratio: int,
) -> tuple[FloatArray, FloatArray]:
    b, n = gains.shape[0], ref_deg.size
    fm = _kernel_model(model, np.float32 if fast_precision(model) == "float32" else np.float64)
    angle = np.empty((b, n))
    pw = np.empty((b, n))
    _fast_kernel(np.ascontiguousarray(gains), np.deg2rad(ref_deg), pw0_us, pw_upper_us, ts_s,
                 tau_s, ratio, model.pw_lags, fm.w1t, fm.b1, fm.w2, fm.b2, fm.x_mean,
                 fm.x_inv_std, fm.y_mean, fm.y_std, fm.residual, fm.exact_tanh, DIVERGED_DEG,
                 bool(model.time_input), float(model.ts_s), angle, pw)
    return angle, pw


def warm_up() -> float:
    """Compile (or load from numba's on-disk cache) the fast kernel; return the seconds taken.

    Call it once at process start (a worker, the CLI) so the first tuning does not pay for it.
    """
    start = time.perf_counter()
    rng = np.random.default_rng(0)
    model = NarxMlp(pw_lags=1, angle_lags=1, ts_s=0.02, w1=rng.normal(size=(4, 2)),
                    b1=np.zeros(4), w2=rng.normal(size=4) * 0.1, b2=0.0,
                    x_mean=np.zeros(2), x_std=np.ones(2), y_mean=0.0, y_std=1.0)
    simulate_closed_loop(model, [[1.0, 2.0, 30.0, 5.0]], np.full(8, 10.0), pw0_us=100.0,
                         pw_upper_us=200.0, fast=True)
    return time.perf_counter() - start


# --- objective -------------------------------------------------------------------------------

def closed_loop_cost(
    t_s: npt.ArrayLike, ref_deg: npt.ArrayLike, angle_deg: npt.ArrayLike, transient_s: float,
) -> CostBreakdown:
    """Tuning objective of each run (row of ``angle_deg``): J = RMSE + transient RMSE (deg).

    The transient window is ``t < transient_s`` from the start of the run. A run that diverged
    (any non-finite or out-of-range angle) costs :data:`UNSTABLE_COST`; a run whose angle never
    came within the tracking band of ``nmes.metrics`` (TEC "NC") costs
    :data:`NON_TRACKING_COST` + J, so that optimisers can still rank such runs.
    """
    t = np.asarray(t_s, dtype=np.float64)
    ref = np.asarray(ref_deg, dtype=np.float64)
    angle = np.atleast_2d(np.asarray(angle_deg, dtype=np.float64))
    if angle.shape[1] != ref.size or t.size != ref.size:
        raise ValueError("t_s, ref_deg and the rows of angle_deg must have one length")
    window = (t - t[0]) < transient_s
    if not np.any(window):
        raise ValueError(f"transient window of {transient_s:g} s holds no sample")
    with np.errstate(invalid="ignore"):
        unstable = ~np.all(np.isfinite(angle) & (np.abs(angle) <= DIVERGED_DEG), axis=1)
        err = np.where(unstable[:, None], 0.0, angle - ref)
        rmse = np.sqrt(np.mean(err**2, axis=1))
        rmse_tr = np.sqrt(np.mean(err[:, window] ** 2, axis=1))
        tracking = np.any(np.abs(err) <= TRACKING_BAND_DEG, axis=1) & ~unstable
    cost = rmse + rmse_tr
    cost = np.where(tracking, cost, NON_TRACKING_COST + cost)
    cost = np.where(unstable, UNSTABLE_COST, cost)
    nan = np.full_like(rmse, np.nan)
    return CostBreakdown(cost=cost, rmse_deg=np.where(unstable, nan, rmse),
                         transient_rmse_deg=np.where(unstable, nan, rmse_tr),
                         unstable=unstable, tracking=tracking)


def result_cost(result: ClosedLoopResult, transient_s: float) -> CostBreakdown:
    """:func:`closed_loop_cost` of a simulation result."""
    return closed_loop_cost(result.t_s, result.ref_deg, result.angle_deg, transient_s)


def transient_s_of(reference: Reference | str) -> float:
    """Transient window of the tuning objective for a named reference (s)."""
    return TRANSIENT_S[Reference(reference).value]
