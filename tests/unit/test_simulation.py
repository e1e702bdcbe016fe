"""Closed-loop simulator (SPEC 5.1): reference path == real-time controller, fast path close."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmes import paper
from nmes.control import RiseController, deliver_pw
from nmes.metrics import rmse_deg, tec_s
from nmes.narx import NarxMlp
from nmes.simulation import (
    FAST_COST_RTOL,
    FAST_MODEL_TOL_DEG,
    NON_TRACKING_COST,
    UNSTABLE_COST,
    closed_loop_cost,
    fast_precision,
    float32_error_deg,
    model_ratio,
    reference_trajectory,
    result_cost,
    simulate_closed_loop,
    simulate_closed_loop_models,
    transient_s_of,
)

EMPIRICAL_GAINS = np.array(paper.EMPIRICAL_GAINS, dtype=float)
PW0_US, PW_UPPER_US = 120.0, 300.0


def first_order_model(hidden: int = 12, seed: int = 0, *, pw_lags: int = 1, angle_lags: int = 1,
                      residual: bool = False, time_input: bool = False) -> NarxMlp:
    """A NarxMlp fitted by least squares (random tanh features) to a first-order knee.

    theta(k) = 0.92 theta(k-1) + 0.08 * 70 / (1 + exp(-(PW(k-1) - 180) / 30)): a stable pole
    and a sigmoid recruitment (0.02 s steps), with a steady-state of 35 deg at 180 us. Extra lags
    get random small weights in the features so that the regressor order matters. With
    ``time_input`` the recruitment threshold creeps up by 1 us/s (fatigue), t in [0, 60] s.
    """
    rng = np.random.default_rng(seed)
    n = 6000
    pw = rng.uniform(0, 400, (n, pw_lags))
    th = rng.uniform(-20, 80, (n, angle_lags))
    t = rng.uniform(0, 60, (n, int(time_input)))
    threshold = 180 + (t[:, 0] if time_input else 0.0)
    target = 0.92 * th[:, 0] + 0.08 * 70 / (1 + np.exp(-(pw[:, 0] - threshold) / 30))
    X = np.hstack((pw, th, t))
    x_mean, x_std = X.mean(axis=0), X.std(axis=0)
    w1 = rng.normal(size=(hidden, X.shape[1]))
    w1[:, 1:pw_lags] *= 0.1
    w1[:, pw_lags + 1:pw_lags + angle_lags] *= 0.1
    b1 = rng.normal(size=hidden)
    y = target - th[:, 0] if residual else target
    y_mean, y_std = float(y.mean()), float(y.std())
    feats = np.hstack((np.tanh(((X - x_mean) / x_std) @ w1.T + b1), np.ones((n, 1))))
    sol = np.linalg.lstsq(feats, (y - y_mean) / y_std, rcond=None)[0]
    return NarxMlp(pw_lags, angle_lags, 0.02, w1, b1, sol[:-1], float(sol[-1]), x_mean, x_std,
                   y_mean, y_std, residual, time_input)


def scalar_loop(model: NarxMlp, gains: np.ndarray, ref_deg: np.ndarray, *, pw0_us: float,
                pw_upper_us: float, ratio: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The real-time controller driving the model tick by tick, written out independently."""
    ctrl = RiseController(*gains, pw0_us=pw0_us, pw_upper_us=pw_upper_us)
    pw_hist = [0.0] * model.pw_lags       # PW(j-1), PW(j-2), ...
    ang_hist = [0.0] * model.angle_lags   # theta(j-1), theta(j-2), ...
    theta = 0.0
    angles, pws = [], []
    for k, r in enumerate(ref_deg):
        if k % ratio == 0 and k > 0:
            clock = [k // ratio * model.ts_s] if model.time_input else []
            theta = float(model.predict(np.array(pw_hist + ang_hist + clock))[0])
        angles.append(theta)
        pw = ctrl.step(math.radians(r), math.radians(theta))
        pws.append(pw)
        if k % ratio == 0:
            pw_hist = [pw, *pw_hist[:-1]]
            ang_hist = [theta, *ang_hist[:-1]]
    return np.array(angles), np.array(pws)


@pytest.fixture(scope="module")
def model() -> NarxMlp:
    return first_order_model()


@pytest.mark.parametrize("reference", ["sine", "step"])
@pytest.mark.parametrize("lags,residual,time_input", [
    ((1, 1), False, False), ((2, 3), False, False), ((3, 2), True, False),
    ((2, 3), False, True), ((3, 2), True, True)])
def test_reference_path_equals_scalar_controller(reference: str, lags: tuple[int, int],
                                                 residual: bool, time_input: bool) -> None:
    model = first_order_model(pw_lags=lags[0], angle_lags=lags[1], residual=residual,
                              time_input=time_input)
    gains = EMPIRICAL_GAINS[[0, 4]]
    res = simulate_closed_loop(model, gains, reference, pw0_us=PW0_US, pw_upper_us=PW_UPPER_US,
                               duration_s=8.0)
    assert res.angle_deg.shape == res.pw_us.shape == (2, 1600)
    for row in range(2):
        angle, pw = scalar_loop(model, gains[row], res.ref_deg, pw0_us=PW0_US,
                                pw_upper_us=PW_UPPER_US)
        assert np.max(np.abs(res.angle_deg[row] - angle)) <= 1e-9
        assert np.max(np.abs(res.pw_us[row] - pw)) <= 1e-9
    assert np.ptp(res.angle_deg) > 10  # the leg moved: the comparison is not trivial


@pytest.mark.parametrize("fast", [False, True])
def test_batched_rows_equal_single_row_runs(model: NarxMlp, fast: bool) -> None:
    batch = simulate_closed_loop(model, EMPIRICAL_GAINS, "sine", pw0_us=PW0_US,
                                 pw_upper_us=PW_UPPER_US, duration_s=6.0, fast=fast)
    for row, gains in enumerate(EMPIRICAL_GAINS):
        single = simulate_closed_loop(model, gains, "sine", pw0_us=PW0_US,
                                      pw_upper_us=PW_UPPER_US, duration_s=6.0, fast=fast)
        # BLAS may round a batched product differently from a single row (1e-13 deg); the
        # fast kernel computes every row on its own, so it must match exactly.
        atol = 0.0 if fast else 1e-9
        np.testing.assert_allclose(single.angle_deg[0], batch.angle_deg[row], rtol=0, atol=atol)
        np.testing.assert_array_equal(single.pw_us[0], batch.pw_us[row])


@pytest.mark.parametrize("reference", ["sine", pytest.param("step", marks=pytest.mark.slow)])
def test_fast_path_costs_within_tolerance_of_reference(model: NarxMlp, reference: str) -> None:
    assert fast_precision(model) == "float32"
    ref = simulate_closed_loop(model, EMPIRICAL_GAINS, reference, pw0_us=PW0_US,
                               pw_upper_us=PW_UPPER_US)
    fast = simulate_closed_loop(model, EMPIRICAL_GAINS, reference, pw0_us=PW0_US,
                                pw_upper_us=PW_UPPER_US, fast=True)
    c_ref = result_cost(ref, transient_s_of(reference)).cost
    c_fast = result_cost(fast, transient_s_of(reference)).cost
    rel = np.abs(c_fast - c_ref) / c_ref
    print(f"{reference}: fast vs reference cost, max relative difference {rel.max():.2e}")
    assert np.all(rel <= FAST_COST_RTOL)
    # the fast path is an approximation, not a copy of the reference path
    assert fast.pw_us.shape == ref.pw_us.shape


@pytest.mark.slow  # compiles and runs the float64 fast path on a large model
def test_ill_conditioned_model_runs_the_fast_path_in_float64() -> None:
    # 100 least-squares tanh features: large cancelling output weights, float32 loses ~0.01 deg
    model = first_order_model(hidden=100)
    assert float32_error_deg(model) > FAST_MODEL_TOL_DEG
    assert fast_precision(model) == "float64"
    ref = simulate_closed_loop(model, EMPIRICAL_GAINS, "sine", pw0_us=PW0_US,
                               pw_upper_us=PW_UPPER_US, duration_s=10.0)
    fast = simulate_closed_loop(model, EMPIRICAL_GAINS, "sine", pw0_us=PW0_US,
                                pw_upper_us=PW_UPPER_US, duration_s=10.0, fast=True)
    c_ref, c_fast = result_cost(ref, 2.5).cost, result_cost(fast, 2.5).cost
    assert np.all(np.abs(c_fast - c_ref) <= 1e-6 * c_ref)


@pytest.mark.parametrize("fast", [False, True])
def test_saturation_and_integer_pw(model: NarxMlp, fast: bool) -> None:
    upper = 150.0
    res = simulate_closed_loop(model, EMPIRICAL_GAINS, "step", pw0_us=PW0_US, pw_upper_us=upper,
                               duration_s=10.0, fast=fast)
    assert res.pw_us.max() == upper  # a 40 deg step needs more than 150 us: saturated
    assert res.pw_us.min() >= 0.0
    np.testing.assert_array_equal(res.pw_us, np.rint(res.pw_us))


@pytest.mark.parametrize("fast", [False, True])
def test_starts_at_rest_with_pw0(model: NarxMlp, fast: bool) -> None:
    res = simulate_closed_loop(model, EMPIRICAL_GAINS, "sine", pw0_us=PW0_US,
                               pw_upper_us=PW_UPPER_US, duration_s=1.0, fast=fast)
    ratio = model_ratio(model, 0.005)
    # at rest during the first model interval
    np.testing.assert_array_equal(res.angle_deg[:, :ratio], 0.0)
    # k = 0: d = 0 and u = v[0] = Ts ((ks + 1) alpha2 e2 + beta sgn e2), e2 = alpha1 e1
    e1 = math.radians(res.ref_deg[0])
    a1, a2, ks, beta = EMPIRICAL_GAINS.T
    u0 = 0.005 * ((ks + 1) * a2 * a1 * e1 + beta)
    np.testing.assert_array_equal(res.pw_us[:, 0], deliver_pw(PW0_US, u0, PW_UPPER_US))
    assert np.all(np.abs(res.pw_us[:, 0] - PW0_US) <= 1.0)
    # the first model step sees PW(0) = the PW of tick 0 and the resting angle
    expected = model.predict(np.column_stack((res.pw_us[:, 0], np.zeros(5))))
    np.testing.assert_allclose(res.angle_deg[:, ratio], expected, rtol=0, atol=1e-4)


def _diverging_model() -> NarxMlp:
    # residual model that adds about 1 deg per model step whatever the input: leaves +-180 deg
    return NarxMlp(1, 1, 0.02, w1=np.zeros((2, 2)), b1=np.zeros(2), w2=np.zeros(2), b2=1.0,
                   x_mean=np.zeros(2), x_std=np.ones(2), y_mean=0.0, y_std=1.0, residual=True)


@pytest.mark.parametrize("reference", ["sine", "step"])
def test_ensemble_reference_path_equals_one_run_per_model(reference: str) -> None:
    # members of other lags, a time input, another sample time (its own pass) and one that
    # diverges: each block of the one-pass run must equal that model's own run to the bit
    fine = first_order_model(seed=3)
    fine = NarxMlp(**{**fine.to_arrays(), "ts_s": 0.01})
    models = [first_order_model(seed=0), _diverging_model(),
              first_order_model(seed=1, pw_lags=2, angle_lags=3, time_input=True), fine,
              first_order_model(seed=2, pw_lags=3, angle_lags=2, residual=True)]
    together = simulate_closed_loop_models(models, EMPIRICAL_GAINS, reference, pw0_us=PW0_US,
                                           pw_upper_us=PW_UPPER_US, duration_s=12.0)
    assert len(together) == len(models)
    for model, res in zip(models, together, strict=True):
        alone = simulate_closed_loop(model, EMPIRICAL_GAINS, reference, pw0_us=PW0_US,
                                     pw_upper_us=PW_UPPER_US, duration_s=12.0)
        np.testing.assert_array_equal(res.angle_deg, alone.angle_deg)
        np.testing.assert_array_equal(res.pw_us, alone.pw_us)
        np.testing.assert_array_equal(res.t_s, alone.t_s)
        assert not res.fast
    assert np.isnan(together[1].angle_deg[:, -1]).all()  # the diverging member did diverge
    assert np.ptp(together[0].angle_deg) > 10
    with pytest.raises(ValueError, match="at least one model"):
        simulate_closed_loop_models([], EMPIRICAL_GAINS, reference, pw0_us=PW0_US,
                                    pw_upper_us=PW_UPPER_US)


@pytest.mark.parametrize("fast", [False, True])
def test_diverging_model_gets_finite_penalty(fast: bool) -> None:
    res = simulate_closed_loop(_diverging_model(), EMPIRICAL_GAINS[:2], "sine", pw0_us=PW0_US,
                               pw_upper_us=PW_UPPER_US, duration_s=20.0, fast=fast)
    assert np.isnan(res.angle_deg[:, -1]).all()
    assert (res.pw_us[:, -1] == 0).all()  # no stimulation once the angle is unreadable
    cost = result_cost(res, 2.5)
    assert cost.unstable.all()
    np.testing.assert_array_equal(cost.cost, UNSTABLE_COST)


@pytest.mark.parametrize("fast", [False, True])
def test_non_finite_model_gets_finite_penalty(model: NarxMlp, fast: bool) -> None:
    w2 = model.w2.copy()
    w2[0] = np.nan
    broken = NarxMlp(**{**model.to_arrays(), "w2": w2})
    res = simulate_closed_loop(broken, EMPIRICAL_GAINS[:1], "step", pw0_us=PW0_US,
                               pw_upper_us=PW_UPPER_US, duration_s=2.0, fast=fast)
    assert result_cost(res, 5.0).cost[0] == UNSTABLE_COST


def test_non_tracking_run_is_penalised_consistently_with_tec() -> None:
    still = NarxMlp(1, 1, 0.02, w1=np.zeros((2, 2)), b1=np.zeros(2), w2=np.zeros(2), b2=0.0,
                    x_mean=np.zeros(2), x_std=np.ones(2), y_mean=0.0, y_std=1.0)
    res = simulate_closed_loop(still, EMPIRICAL_GAINS[:1], "step", pw0_us=PW0_US,
                               pw_upper_us=PW_UPPER_US, duration_s=10.0)
    assert tec_s(res.t_s, res.ref_deg, res.angle_deg[0]) is None
    cost = result_cost(res, 5.0)
    assert not cost.tracking[0] and not cost.unstable[0]
    assert cost.cost[0] == pytest.approx(NON_TRACKING_COST + 80.0)  # 40 deg whole + transient


def test_cost_is_rmse_plus_transient_rmse(model: NarxMlp) -> None:
    res = simulate_closed_loop(model, EMPIRICAL_GAINS, "sine", pw0_us=PW0_US,
                               pw_upper_us=PW_UPPER_US, duration_s=10.0)
    cost = result_cost(res, 2.5)
    window = res.t_s < 2.5
    for row in range(5):
        whole = rmse_deg(res.ref_deg, res.angle_deg[row])
        tr = rmse_deg(res.ref_deg[window], res.angle_deg[row, window])
        assert cost.tracking[row]
        assert cost.cost[row] == pytest.approx(whole + tr, rel=1e-12)
        assert cost.rmse_deg[row] == pytest.approx(whole, rel=1e-12)


def test_reference_array_and_named_reference_agree(model: NarxMlp) -> None:
    t, ref = reference_trajectory("sine", "healthy", duration_s=4.0)
    named = simulate_closed_loop(model, EMPIRICAL_GAINS[:2], "sine", pw0_us=PW0_US,
                                 pw_upper_us=PW_UPPER_US, duration_s=4.0)
    given = simulate_closed_loop(model, EMPIRICAL_GAINS[:2], ref, pw0_us=PW0_US,
                                 pw_upper_us=PW_UPPER_US)
    np.testing.assert_array_equal(named.angle_deg, given.angle_deg)
    np.testing.assert_array_equal(named.t_s, t)


def test_bad_inputs_are_rejected(model: NarxMlp) -> None:
    with pytest.raises(ValueError, match="gains must have shape"):
        simulate_closed_loop(model, [1.0, 2.0, 3.0], "sine", pw0_us=100, pw_upper_us=200)
    with pytest.raises(ValueError, match="> 0"):
        simulate_closed_loop(model, [1.0, -2.0, 3.0, 4.0], "sine", pw0_us=100, pw_upper_us=200)
    with pytest.raises(ValueError, match="pw_upper_us"):
        simulate_closed_loop(model, [1.0, 2.0, 3.0, 4.0], "sine", pw0_us=100, pw_upper_us=500)
    with pytest.raises(ValueError, match="whole multiple"):
        simulate_closed_loop(model, [1.0, 2.0, 3.0, 4.0], "sine", pw0_us=100, pw_upper_us=200,
                             ts_s=0.003)
    with pytest.raises(ValueError, match="finite degrees"):
        simulate_closed_loop(model, [1.0, 2.0, 3.0, 4.0], [1.0, np.nan], pw0_us=100,
                             pw_upper_us=200)
    with pytest.raises(ValueError, match="transient window"):
        closed_loop_cost([1.0, 2.0], [0.0, 0.0], [[0.0, 0.0]], 0.0)


@pytest.mark.slow
@pytest.mark.parametrize("reference", ["sine", "step"])
def test_time_input_fast_path_within_tolerance_and_time_matters(reference: str) -> None:
    model = first_order_model(pw_lags=2, angle_lags=2, time_input=True)
    ref = simulate_closed_loop(model, EMPIRICAL_GAINS, reference, pw0_us=PW0_US,
                               pw_upper_us=PW_UPPER_US, duration_s=30.0)
    fast = simulate_closed_loop(model, EMPIRICAL_GAINS, reference, pw0_us=PW0_US,
                                pw_upper_us=PW_UPPER_US, duration_s=30.0, fast=True)
    c_ref = result_cost(ref, transient_s_of(reference)).cost
    c_fast = result_cost(fast, transient_s_of(reference)).cost
    assert np.all(np.abs(c_fast - c_ref) <= FAST_COST_RTOL * c_ref)
    # fatigue: the same angle takes more PW late in the run; the controller has to push
    step = simulate_closed_loop(model, EMPIRICAL_GAINS[:1], "step", pw0_us=PW0_US,
                                pw_upper_us=PW_UPPER_US, duration_s=40.0, fast=True)
    pw = step.pw_us[0]
    assert pw[-1000:].mean() > pw[2000:3000].mean() + 10.0
