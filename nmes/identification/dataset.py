"""NARX datasets from recordings: resampling, regressors per recording, chronological splits.

Regressors are built inside each recording only: a row never mixes the end of one run with the
start of the next, since the leg was at rest (and the muscle had recovered) between them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from nmes.recordings import Recording

FloatArray = npt.NDArray[np.float64]

RESAMPLE_TOLERANCE = 1e-6
"""Relative tolerance under which a recording's step counts as equal to the model's Ts."""


@dataclass(frozen=True)
class Series:
    """One recording resampled to the model's Ts: PW (us) and knee angle (deg) per sample.

    ``t_s`` is the run time of each sample (s), the clock of a model with a time input; None
    means the series starts its run (t = k Ts, set by whoever builds the regressors).
    """

    name: str
    pw_us: FloatArray
    angle_deg: FloatArray
    t_s: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.pw_us.size)


@dataclass(frozen=True)
class NarxDataset:
    """Regressors and targets of a list of recordings.

    Attributes
    ----------
    X : (N, m + n) regressors [PW(k-1..k-m), theta(k-1..k-n)] (us, deg), plus a last column
        t_s(k) (s) with ``time_input``.
    y : (N,) targets theta(k) (deg).
    segments : per recording, the ``(start, stop)`` rows of X and y that come from it.
    series : the resampled recordings themselves (used for free-run training and evaluation).
    pw_lags, angle_lags : m and n.
    """

    X: FloatArray
    y: FloatArray
    segments: list[tuple[int, int]]
    series: list[Series]
    pw_lags: int
    angle_lags: int
    time_input: bool = False

    def __len__(self) -> int:
        return int(self.y.size)

    @property
    def max_lag(self) -> int:
        """max(m, n): the number of leading samples of a recording that only seed regressors."""
        return max(self.pw_lags, self.angle_lags)


def resample(recording: Recording, ts_s: float) -> Series:
    """Sample a recording on a uniform grid of step ``ts_s`` starting at its first instant.

    The grid points are read by linear interpolation, i.e. point samples at the model's ticks, as
    the closed-loop simulator presents the held PW to the model. A recording sampled more
    coarsely than ``ts_s`` is rejected rather than up-sampled into invented detail.

    Raises
    ------
    ValueError
        If ``ts_s`` is not positive or the recording is sampled more coarsely than ``ts_s``.
    """
    if ts_s <= 0:
        raise ValueError(f"the model's sample time must be positive, got {ts_s}")
    label = recording.name or "recording"
    if len(recording) < 2:
        return Series(label, recording.pw_us.copy(), recording.angle_deg.copy(),
                      recording.t_s.copy())
    step = recording.ts_s
    if step > ts_s * (1 + RESAMPLE_TOLERANCE):
        raise ValueError(f"{label}: sampled every {step:g} s, more coarsely than the model's "
                         f"{ts_s:g} s; record at {ts_s:g} s or faster")
    t = recording.t_s
    n = int(np.floor((t[-1] - t[0]) / ts_s * (1 + RESAMPLE_TOLERANCE))) + 1
    grid = t[0] + ts_s * np.arange(n)
    return Series(label, np.interp(grid, t, recording.pw_us),
                  np.interp(grid, t, recording.angle_deg), grid)


def series_clock(series: Series, ts_s: float) -> FloatArray:
    """Run time of each sample (s): ``series.t_s``, or k ts_s if the series has no clock."""
    if series.t_s is not None:
        return series.t_s
    return ts_s * np.arange(len(series), dtype=np.float64)


def regressors(series: Series, pw_lags: int, angle_lags: int, time_input: bool = False,
               ts_s: float = 0.02) -> tuple[FloatArray, FloatArray]:
    """Regressor rows and targets of one resampled recording (empty if it is too short).

    With ``time_input`` the last column is the run time of the predicted sample
    (:func:`series_clock`, ``ts_s`` for a series without a clock).
    """
    start = max(pw_lags, angle_lags)
    rows = max(len(series) - start, 0)
    X = np.empty((rows, pw_lags + angle_lags + int(time_input)))
    for i in range(pw_lags):
        X[:, i] = series.pw_us[start - 1 - i:start - 1 - i + rows]
    for j in range(angle_lags):
        X[:, pw_lags + j] = series.angle_deg[start - 1 - j:start - 1 - j + rows]
    if time_input:
        X[:, -1] = series_clock(series, ts_s)[start:start + rows]
    return X, series.angle_deg[start:start + rows].copy()


def dataset_from_series(series: Sequence[Series], pw_lags: int, angle_lags: int,
                        time_input: bool = False, ts_s: float = 0.02) -> NarxDataset:
    """Stack the regressors of several resampled recordings, keeping their boundaries."""
    xs, ys, segments = [], [], []
    row = 0
    for s in series:
        X, y = regressors(s, pw_lags, angle_lags, time_input, ts_s)
        xs.append(X)
        ys.append(y)
        segments.append((row, row + y.size))
        row += y.size
    X_all = np.concatenate(xs) if xs else np.empty((0, pw_lags + angle_lags + int(time_input)))
    y_all = np.concatenate(ys) if ys else np.empty(0)
    return NarxDataset(X_all, y_all, segments, list(series), pw_lags, angle_lags, time_input)


def split_series(series: Sequence[Series], fractions: Sequence[float],
                 min_samples: int) -> list[list[Series]]:
    """Chronological split of the concatenated data into consecutive parts.

    The recordings are taken in the order given (oldest first); the parts cover the data in
    time order, e.g. ``fractions=(0.85, 0.15)`` keeps the newest 15% apart. A recording that
    straddles a cut is cut in two; a piece shorter than ``min_samples`` is dropped, since it
    cannot form a regressor.
    """
    total = sum(len(s) for s in series)
    cuts = np.round(np.cumsum(fractions) / np.sum(fractions) * total).astype(int)
    parts: list[list[Series]] = [[] for _ in fractions]
    offset = 0
    for s in series:
        lo = 0
        for p, cut in enumerate(cuts):
            hi = min(max(cut - offset, 0), len(s))
            if hi - lo >= min_samples:
                clock = None if s.t_s is None else s.t_s[lo:hi]
                parts[p].append(Series(s.name, s.pw_us[lo:hi], s.angle_deg[lo:hi], clock))
            lo = max(lo, hi)
        offset += len(s)
    return parts
