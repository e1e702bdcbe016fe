"""Training loops: one step ahead by full-batch L-BFGS; free run by BPTT on windows with Adam."""

from __future__ import annotations

import copy
import itertools
import os
from collections.abc import Callable, Sequence

import numpy as np
import torch

from nmes.identification.config import IdentificationConfig
from nmes.identification.dataset import Series, dataset_from_series, series_clock, split_series
from nmes.identification.torch_narx import DTYPE, NarxNet, Standardisation, residual_target

Progress = Callable[[int, float], None]

WARM_START_EPOCHS = 10
"""L-BFGS outer steps of one-step training before free-run training starts."""
FREE_RUN_DTYPE = torch.float32
"""Back-propagation through time is overhead-bound; float32 runs it about three times faster."""
GRAD_CLIP = 1.0
VALIDATION_CHUNK = 250
"""Free-run validation chunk (model samples, 5 s at 0.02 s), seeded with measured angles."""
"""Gradient norm clip for back-propagation through time, which can explode on long windows."""


TORCH_THREADS = 1
"""Intra-op threads for training. The matrices are small (at most 3,000 x 250 per step), so a
second thread buys little, and on a shared, busy machine OpenMP threads contending for cores
made training 3-8 times slower (measured, see docs/identification.md)."""


def set_threads() -> None:
    """Limit torch's intra-op threads (never more than the machine's cores)."""
    torch.set_num_threads(max(1, min(TORCH_THREADS, os.cpu_count() or 1)))


def fit(series: Sequence[Series], config: IdentificationConfig, seed: int,
        progress: Progress | None) -> NarxNet:
    """Train a network on resampled recordings (oldest first) with ``config``."""
    set_threads()
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    m, n = config.pw_lags, config.angle_lags
    min_len = config.max_lag + 1
    if config.val_fraction > 0:
        train_part, val_part = split_series(series, (1 - config.val_fraction,
                                                     config.val_fraction), min_len)
    else:
        train_part, val_part = [s for s in series if len(s) >= min_len], []
    data = dataset_from_series(train_part, m, n, config.time_input, config.ts_s)
    norm = Standardisation.fit(data, config.residual)
    # anchors after the standardisation: they add knowledge, not a shift of the data's scale
    train_part = [*train_part, *rest_anchors(train_part, config)]
    # one epoch count across warm start, free-run training and restarts
    epochs = itertools.count()
    report = None if progress is None else (lambda _e, loss: progress(next(epochs), loss))
    best: tuple[float, NarxNet] | None = None
    # Restarts draw their initial weights from the same seeded stream: one seed, one model.
    for _ in range(config.restarts):
        net = NarxNet(m, n, config.hidden_units, config.residual, norm, config.time_input,
                      config.monotone_pw)
        if config.objective == "one_step":
            val = _fit_one_step(net, train_part, val_part, config, config.max_epochs, gen,
                                report)
        else:
            _fit_one_step(net, train_part, [], config, WARM_START_EPOCHS, gen, report)
            val = _fit_free_run(net, train_part, val_part, config, gen, report)
        if best is None or val < best[0]:
            best = (val, net)
    assert best is not None
    return best[1]


def rest_anchors(part: Sequence[Series], config: IdentificationConfig) -> list[Series]:
    """Synthetic rest segments (see ``IdentificationConfig.rest_anchor_s``), or none."""
    n = round(config.rest_anchor_s / config.ts_s)
    if n <= config.max_lag or not part:
        return []
    low = 0.5 * min(float(np.min(s.pw_us)) for s in part)
    clock = config.ts_s * np.arange(n, dtype=np.float64)
    return [Series(f"rest-anchor-{pw:.0f}us", np.full(n, pw), np.zeros(n), clock)
            for pw in (0.0, low)]


def _one_step_tensors(net: NarxNet, part: Sequence[Series],
                      config: IdentificationConfig) -> tuple[torch.Tensor, torch.Tensor]:
    data = dataset_from_series(part, config.pw_lags, config.angle_lags, config.time_input,
                               config.ts_s)
    target = residual_target(data) if config.residual else data.y
    z = net.standardise(torch.as_tensor(data.X, dtype=DTYPE))
    y = (torch.as_tensor(target, dtype=DTYPE) - net.y_mean) / net.y_std
    return z, y


def _penalty(net: NarxNet, weight_decay: float) -> torch.Tensor:
    return weight_decay * (net.hidden.weight.square().sum() + net.out.weight.square().sum())


def _fit_one_step(net: NarxNet, train_part: Sequence[Series], val_part: Sequence[Series],
                  config: IdentificationConfig, epochs: int, gen: torch.Generator,
                  progress: Progress | None) -> float:
    """Series-parallel training: full-batch L-BFGS on the standardised one-step MSE.

    Returns the best validation loss (inf without validation data)."""
    z, y = _one_step_tensors(net, train_part, config)
    z_val, y_val = _one_step_tensors(net, val_part, config) if val_part else (None, None)
    noise_cols = slice(config.pw_lags, config.pw_lags + config.angle_lags)
    noise_scale = config.noise_std_deg / net.x_std[noise_cols]
    opt = torch.optim.LBFGS(net.parameters(), lr=1.0, max_iter=config.lbfgs_iter,
                            history_size=50, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-10, tolerance_change=1e-14)
    z_in = z
    stopper = _EarlyStopping(net, config.patience)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = torch.mean((net.forward_z(z_in) - y) ** 2) + _penalty(net, config.weight_decay)
        loss.backward()
        return loss

    for epoch in range(epochs):
        if config.noise_std_deg > 0:
            # Fresh noise per outer step (fixed within it, so the line search sees one function).
            z_in = z.clone()
            z_in[:, noise_cols] += torch.randn(z[:, noise_cols].shape, generator=gen,
                                               dtype=DTYPE) * noise_scale
        loss = float(opt.step(closure).detach())
        if progress is not None:
            progress(epoch, loss)
        if z_val is not None and y_val is not None:
            with torch.no_grad():
                val = float(torch.mean((net.forward_z(z_val) - y_val) ** 2))
            if stopper.update(val):
                break
    stopper.restore()
    return stopper.best


def _windows(part: Sequence[Series], length: int, stride: int, lag: int, ts_s: float = 0.02
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All windows of ``lag + length`` samples inside each recording, as (W, lag + length).

    Returns PW, angle and the run time of each sample (for a model with a time input).
    """
    pw, theta, clock = [], [], []
    for s in part:
        t = series_clock(s, ts_s)
        for start in range(0, len(s) - lag - length + 1, stride):
            pw.append(s.pw_us[start:start + lag + length])
            theta.append(s.angle_deg[start:start + lag + length])
            clock.append(t[start:start + lag + length])
    return (torch.as_tensor(np.array(pw), dtype=FREE_RUN_DTYPE),
            torch.as_tensor(np.array(theta), dtype=FREE_RUN_DTYPE),
            torch.as_tensor(np.array(clock), dtype=FREE_RUN_DTYPE))


def _fit_free_run(net: NarxNet, train_part: Sequence[Series], val_part: Sequence[Series],
                  config: IdentificationConfig, gen: torch.Generator,
                  progress: Progress | None) -> float:
    """Simulation-error training: BPTT through free runs of windows, early stopping.

    Returns the best validation free-run MSE (deg^2; inf without validation data)."""
    net.to(FREE_RUN_DTYPE)
    try:
        return _free_run_epochs(net, train_part, val_part, config, gen, progress)
    finally:
        net.to(DTYPE)


def _free_run_epochs(net: NarxNet, train_part: Sequence[Series], val_part: Sequence[Series],
                     config: IdentificationConfig, gen: torch.Generator,
                     progress: Progress | None) -> float:
    lag = config.max_lag
    longest = max(len(s) for s in train_part) - lag
    length = max(1, min(config.window_samples, longest))
    pw, theta, clock = _windows(train_part, length, config.window_stride, lag, config.ts_s)
    longest_val = max((len(s) for s in val_part), default=0) - lag
    val_length = max(1, min(VALIDATION_CHUNK, longest_val))
    scale = float(net.x_std[config.pw_lags])  # angle std: the loss in standardised units
    opt = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    stopper = _EarlyStopping(net, config.patience)
    for epoch in range(config.max_epochs):
        order = torch.randperm(pw.shape[0], generator=gen)[:config.windows_per_epoch]
        total = 0.0
        for batch in order.split(config.batch_windows):
            noise = None
            if config.noise_std_deg > 0:
                noise = torch.randn(batch.numel(), length, generator=gen,
                                    dtype=FREE_RUN_DTYPE) * config.noise_std_deg
            opt.zero_grad()
            sim = net.free_run(pw[batch], theta[batch, :lag], noise, clock[batch])
            loss = torch.mean(((sim - theta[batch, lag:]) / scale) ** 2)
            (loss + _penalty(net, config.weight_decay)).backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), GRAD_CLIP)
            opt.step()
            total += float(loss.detach()) * batch.numel()
        if progress is not None:
            progress(epoch, total / order.numel())
        if val_part and stopper.update(_free_run_mse(net, val_part, lag, val_length,
                                                     config.ts_s)):
            break
    stopper.restore()
    return stopper.best


def _free_run_mse(net: NarxNet, part: Sequence[Series], lag: int, length: int,
                  ts_s: float = 0.02) -> float:
    """Mean squared free-run error (deg^2) over consecutive validation chunks, run as a batch.

    Each chunk of ``length`` samples is seeded with its measured angles: one batched run
    instead of a long sequential one keeps the check cheap at every epoch.
    """
    pw, theta, clock = _windows(part, length, length, lag, ts_s)
    if pw.shape[0] == 0:
        return float("inf")
    with torch.no_grad():
        sim = net.free_run(pw, theta[:, :lag], t_s=clock)
        err = float(torch.mean((sim - theta[:, lag:]) ** 2))
    return err if np.isfinite(err) else float("inf")


class _EarlyStopping:
    """Keep the best weights by validation loss; stop after ``patience`` epochs without gain."""

    def __init__(self, net: NarxNet, patience: int) -> None:
        self.net, self.patience = net, patience
        self.best = float("inf")
        self.best_state: dict[str, torch.Tensor] | None = None
        self.waited = 0

    def update(self, val_loss: float) -> bool:
        """Record one epoch's validation loss; True when training should stop."""
        if val_loss < self.best:
            self.best, self.waited = val_loss, 0
            self.best_state = copy.deepcopy(self.net.state_dict())
            return False
        self.waited += 1
        return self.waited >= self.patience

    def restore(self) -> None:
        """Load the best weights seen (no-op without validation)."""
        if self.best_state is not None:
            self.net.load_state_dict(self.best_state)
