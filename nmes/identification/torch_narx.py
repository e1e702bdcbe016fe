"""The NARX network in torch: training graph, batched free run, export to :class:`NarxMlp`.

The network works on standardised regressors and output, exactly as :class:`nmes.narx.NarxMlp`
evaluates it, so that the exported numpy model gives the same predictions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from nmes.identification.dataset import NarxDataset
from nmes.narx import NarxMlp

DTYPE = torch.float64
"""float64 keeps L-BFGS line searches stable and the numpy export bit-close."""


@dataclass(frozen=True)
class Standardisation:
    """Means and standard deviations of the regressors and of the network's output."""

    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: float
    y_std: float

    @classmethod
    def fit(cls, data: NarxDataset, residual: bool) -> Standardisation:
        """Fit on the training rows; a constant column keeps a unit scale."""
        if len(data) == 0:
            raise ValueError("no training samples: the recordings are shorter than the lags")
        target = residual_target(data) if residual else data.y
        x_std = data.X.std(axis=0)
        y_std = float(target.std())
        return cls(data.X.mean(axis=0), np.where(x_std > 1e-12, x_std, 1.0),
                   float(target.mean()), y_std if y_std > 1e-12 else 1.0)


def residual_target(data: NarxDataset) -> np.ndarray:
    """theta(k) - theta(k-1) for every row."""
    return np.asarray(data.y - data.X[:, data.pw_lags], dtype=np.float64)


class NarxNet(torch.nn.Module):
    """One hidden tanh layer and a linear output, with the standardisation as buffers."""

    def __init__(self, pw_lags: int, angle_lags: int, hidden_units: int, residual: bool,
                 norm: Standardisation, time_input: bool = False,
                 monotone_pw: bool = False) -> None:
        super().__init__()
        self.pw_lags, self.angle_lags, self.residual = pw_lags, angle_lags, residual
        self.time_input, self.monotone_pw = time_input, monotone_pw
        n_in = pw_lags + angle_lags + int(time_input)
        self.hidden = torch.nn.Linear(n_in, hidden_units, dtype=DTYPE)
        self.out = torch.nn.Linear(hidden_units, 1, dtype=DTYPE)
        self.x_mean: torch.Tensor
        self.x_std: torch.Tensor
        self.register_buffer("x_mean", torch.as_tensor(norm.x_mean, dtype=DTYPE))
        self.register_buffer("x_std", torch.as_tensor(norm.x_std, dtype=DTYPE))
        self.y_mean, self.y_std = norm.y_mean, norm.y_std

    def forward_z(self, z: torch.Tensor) -> torch.Tensor:
        """Standardised regressors (N, n_inputs) -> standardised output (N,)."""
        pre = torch.nn.functional.linear(z, self.input_weight(), self.hidden.bias)
        return self.out(torch.tanh(pre)).squeeze(-1)

    def input_weight(self) -> torch.Tensor:
        """First-layer weights; with ``monotone_pw`` the output cannot fall as PW rises.

        Every PW weight of unit h takes the sign of its output weight (w2_h w1_hi >= 0), so the
        derivative of the output with respect to each PW regressor is >= 0 everywhere, also
        outside the PW range of the training data.
        """
        w = self.hidden.weight
        if not self.monotone_pw:
            return w
        m = self.pw_lags
        sign = torch.sign(self.out.weight[0].detach())[:, None]
        return torch.cat((w[:, :m].abs() * sign, w[:, m:]), dim=1)

    def standardise(self, x: torch.Tensor) -> torch.Tensor:
        """Regressors in us and deg -> standardised regressors."""
        return (x - self.x_mean) / self.x_std

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """One-step prediction of theta(k) (deg) from regressors in us and deg."""
        y = self.forward_z(self.standardise(x)) * self.y_std + self.y_mean
        return y + x[:, self.pw_lags] if self.residual else y

    def free_run(self, pw_us: torch.Tensor, angle_seed_deg: torch.Tensor,
                 noise_deg: torch.Tensor | None = None,
                 t_s: torch.Tensor | None = None) -> torch.Tensor:
        """Simulate a batch of sequences in parallel (free-run) mode.

        Parameters
        ----------
        pw_us : (B, T) measured PW per model sample.
        angle_seed_deg : (B, s) the first s = max(m, n) measured angles.
        noise_deg : optional (B, T) noise added to the simulated angle fed back (training only).
        t_s : (B, T) run time of each sample (s); required with ``time_input``.

        Returns
        -------
        (B, T - s) simulated angles for samples s..T-1 (deg).
        """
        m, n = self.pw_lags, self.angle_lags
        s = max(m, n)
        T = pw_us.shape[1]
        w1 = self.input_weight()
        # The PW (and time) part of the first layer does not depend on the simulated state:
        # one matmul.
        pw_lagged = torch.stack([pw_us[:, s - 1 - i:T - 1 - i] for i in range(m)], dim=-1)
        pw_z = (pw_lagged - self.x_mean[:m]) / self.x_std[:m]
        pre = pw_z @ w1[:, :m].T + self.hidden.bias
        if self.time_input:
            if t_s is None:
                raise ValueError("a model with a time input needs the run time of each sample")
            t_z = (t_s[:, s:, None] - self.x_mean[-1]) / self.x_std[-1]
            pre = pre + t_z * w1[:, -1]
        ang = slice(m, m + n)
        w_th = w1[:, ang].T / self.x_std[ang, None]
        b_th = (self.x_mean[ang] / self.x_std[ang]) @ w1[:, ang].T
        w2 = self.out.weight[0] * self.y_std
        b2 = self.out.bias[0] * self.y_std + self.y_mean
        history = [angle_seed_deg[:, s - 1 - j] for j in range(n)]  # newest first
        outputs = []
        # unbind once: indexing pre[:, k] in the loop would make every backward step
        # allocate a gradient of the whole (B, T, H) tensor.
        for k, pre_k in enumerate(pre.unbind(dim=1)):
            fed = history if noise_deg is None else [h + noise_deg[:, k] for h in history]
            h = torch.tanh(pre_k + torch.stack(fed, dim=-1) @ w_th - b_th)
            theta = h @ w2 + b2
            if self.residual:
                theta = theta + history[0]
            outputs.append(theta)
            history = [theta, *history[:-1]]
        return torch.stack(outputs, dim=1)

    def to_narx(self, ts_s: float) -> NarxMlp:
        """Export the weights and standardisation to the numpy contract."""
        def arr(t: torch.Tensor) -> np.ndarray:
            return np.array(t.detach().cpu().numpy(), dtype=np.float64)
        bias = float(self.out.bias.detach()[0])
        return NarxMlp(
            pw_lags=self.pw_lags, angle_lags=self.angle_lags, ts_s=ts_s,
            w1=arr(self.input_weight()), b1=arr(self.hidden.bias),
            w2=arr(self.out.weight[0]), b2=bias,
            x_mean=arr(self.x_mean), x_std=arr(self.x_std),
            y_mean=float(self.y_mean), y_std=float(self.y_std), residual=self.residual,
            time_input=self.time_input,
        )


def free_run_series(narx: NarxMlp, pw_us: np.ndarray, angle_deg: np.ndarray,
                    t0_s: float = 0.0) -> np.ndarray:
    """Batched torch free run of one exported model over one measured sequence.

    Equals ``narx.free_run(pw_us, angle_deg[:max(m, n)], t0_s)`` to rounding, much faster for
    long sequences; returns the full length with the seeds in front, like ``NarxMlp.free_run``.
    """
    s = max(narx.pw_lags, narx.angle_lags)
    net = net_from_narx(narx)
    clock = t0_s + narx.ts_s * torch.arange(len(pw_us), dtype=DTYPE)[None]
    with torch.no_grad():
        sim = net.free_run(torch.as_tensor(pw_us, dtype=DTYPE)[None],
                           torch.as_tensor(angle_deg[:s], dtype=DTYPE)[None], t_s=clock)
    return np.concatenate((np.asarray(angle_deg[:s], dtype=np.float64), sim[0].numpy()))


def net_from_narx(narx: NarxMlp) -> NarxNet:
    """Rebuild the torch network of an exported model."""
    norm = Standardisation(narx.x_mean, narx.x_std, narx.y_mean, narx.y_std)
    net = NarxNet(narx.pw_lags, narx.angle_lags, narx.hidden_units, narx.residual, norm,
                  narx.time_input)
    with torch.no_grad():
        net.hidden.weight.copy_(torch.as_tensor(narx.w1, dtype=DTYPE))
        net.hidden.bias.copy_(torch.as_tensor(narx.b1, dtype=DTYPE))
        net.out.weight.copy_(torch.as_tensor(narx.w2, dtype=DTYPE)[None])
        net.out.bias.fill_(narx.b2)
    return net
