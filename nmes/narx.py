"""A trained NARX network as plain numpy arrays: the contract between identification and tuning.

``nmes.identification`` trains the network with torch and exports it as a :class:`NarxMlp`;
the closed-loop simulator of ``nmes.simulation`` steps it without torch. The model predicts the
knee angle (deg, relative to rest) at sample k from the regressors

    x(k) = [PW(k-1), ..., PW(k-m), theta(k-1), ..., theta(k-n)]

(PW in us, theta in deg) through one hidden layer of tanh units and a linear output, on
standardised inputs and output. With ``residual`` the output is theta(k) - theta(k-1).

With ``time_input`` one more regressor is appended last: t_s(k) = k Ts, the time (s) of the
predicted sample since the run started (sample 0 at t = 0). Muscle fatigue makes the
PW-angle relation drift within a run; the run's clock lets the network model that drift, and
the tuner, which simulates every run from t = 0, knows it too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class NarxMlp:
    """Weights and normalisation of a one-hidden-layer NARX MLP.

    Attributes
    ----------
    pw_lags, angle_lags : m and n, the number of past PW and angle samples in the regressors.
    ts_s : the model's sample time (s).
    w1 : (H, m + n) input weights; b1 : (H,) hidden biases.
    w2 : (H,) output weights; b2 : output bias.
    x_mean, x_std : (m + n,) standardisation of the regressors.
    y_mean, y_std : standardisation of the output.
    residual : the output is the change of angle over one sample, not the angle.
    time_input : a last regressor holds the time of the predicted sample since the run
        started (s); then w1, x_mean and x_std have m + n + 1 columns.
    """

    pw_lags: int
    angle_lags: int
    ts_s: float
    w1: FloatArray
    b1: FloatArray
    w2: FloatArray
    b2: float
    x_mean: FloatArray
    x_std: FloatArray
    y_mean: float
    y_std: float
    residual: bool = False
    time_input: bool = False

    def __post_init__(self) -> None:
        n_in = self.n_inputs
        if self.pw_lags < 1 or self.angle_lags < 1:
            raise ValueError("a NARX model needs at least one PW lag and one angle lag")
        hidden = self.b1.shape[0]
        shapes = {"w1": (hidden, n_in), "w2": (hidden,), "x_mean": (n_in,), "x_std": (n_in,)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected {shape}")

    @property
    def hidden_units(self) -> int:
        """Number of tanh units H."""
        return int(self.b1.shape[0])

    @property
    def n_inputs(self) -> int:
        """Number of regressors: m + n, plus one with ``time_input``."""
        return self.pw_lags + self.angle_lags + int(self.time_input)

    def predict(self, regressors: npt.ArrayLike) -> FloatArray:
        """One-step prediction of theta(k) (deg) for rows of regressors, shape (N, n_inputs).

        Columns: PW(k-1..k-m) (us), theta(k-1..k-n) (deg), then t_s(k) (s) with ``time_input``.
        """
        x = np.atleast_2d(np.asarray(regressors, dtype=np.float64))
        z = (x - self.x_mean) / self.x_std
        y = np.tanh(z @ self.w1.T + self.b1) @ self.w2 + self.b2
        out = y * self.y_std + self.y_mean
        if self.residual:
            out = out + x[:, self.pw_lags]
        return np.asarray(out, dtype=np.float64)

    def free_run(self, pw_us: npt.ArrayLike, angle_init_deg: npt.ArrayLike,
                 t0_s: float = 0.0) -> FloatArray:
        """Simulate the model in parallel (free-run) mode.

        Parameters
        ----------
        pw_us : PW applied at every model sample, shape (N,).
        angle_init_deg : the first ``max(m, n)`` measured angles, which seed the recursion.
        t0_s : with ``time_input``, the run time of ``pw_us[0]`` (s); sample k is at
            t0_s + k Ts.

        Returns
        -------
        The simulated angle (deg), shape (N,); its first ``max(m, n)`` samples are the seeds.
        """
        pw = np.asarray(pw_us, dtype=np.float64)
        start = max(self.pw_lags, self.angle_lags)
        theta = np.zeros(pw.size)
        theta[:start] = np.asarray(angle_init_deg, dtype=np.float64)[:start]
        clock = [t0_s + k * self.ts_s for k in range(pw.size)] if self.time_input else None
        for k in range(start, pw.size):
            parts = [pw[k - self.pw_lags:k][::-1], theta[k - self.angle_lags:k][::-1]]
            if clock is not None:
                parts.append(np.array([clock[k]]))
            theta[k] = self.predict(np.concatenate(parts))[0]
        return theta

    def to_arrays(self) -> dict[str, FloatArray | float | int | bool]:
        """Plain dict of the fields (for serialisation by the caller)."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}
