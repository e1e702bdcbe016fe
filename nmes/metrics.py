"""Metrics of SPEC sections 4 and 6, as plain functions on arrays.

Tracking metrics take the reference and the knee angle in deg and the sample times in s.
A run in which the leg never came within the tracking band of the reference is "NC" (not
calculated): :func:`tec_s` returns ``None`` and :func:`run_metrics` reports RMSE as ``None`` too.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

TRACKING_BAND_DEG = 5.0
LOSS_DURATION_S = 5.0
OP_SETTLE_S = 5.0


def _arrays(*xs: npt.ArrayLike) -> list[npt.NDArray[np.float64]]:
    arrays = [np.asarray(x, dtype=np.float64) for x in xs]
    if len({a.shape for a in arrays}) != 1 or arrays[0].ndim != 1 or arrays[0].size == 0:
        raise ValueError("metric inputs must be non-empty 1-D arrays of one length")
    return arrays


def duration_s(t_s: npt.ArrayLike) -> float:
    """Length of a run sampled at ``t_s``: last minus first instant plus one sample step (s)."""
    (t,) = _arrays(t_s)
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    return float(t[-1] - t[0] + step)


def rmse_deg(ref_deg: npt.ArrayLike, angle_deg: npt.ArrayLike) -> float:
    """Root mean square of reference minus angle over the whole run (deg)."""
    ref, angle = _arrays(ref_deg, angle_deg)
    return float(np.sqrt(np.mean((ref - angle) ** 2)))


def tec_s(
    t_s: npt.ArrayLike, ref_deg: npt.ArrayLike, angle_deg: npt.ArrayLike,
    *, band_deg: float = TRACKING_BAND_DEG, loss_s: float = LOSS_DURATION_S,
) -> float | None:
    """Time of effective control (s), or ``None`` (NC) if the leg never tracked.

    The leg tracks while |reference - angle| <= ``band_deg``. TEC is the first instant, after the
    leg first came within the band, from which the error stays outside the band for ``loss_s``
    in a row; it is the run length if that never happens. ``t_s`` increases.
    """
    t, ref, angle = _arrays(t_s, ref_deg, angle_deg)
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    outside = np.abs(ref - angle) > band_deg
    inside_idx = np.flatnonzero(~outside)
    if inside_idx.size == 0:
        return None
    first = int(inside_idx[0])
    # the runs of samples outside the band after the leg first tracked; the times increase,
    # so a run lasts loss_s as soon as its last sample is loss_s past its first (vectorised:
    # the loop over samples was the largest cost of a run's metrics, computed at every finish)
    edges = np.diff(np.concatenate(([0], outside[first:].astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1) + first
    ends = np.flatnonzero(edges == -1) + first - 1
    lost = t[ends] + step - t[starts] >= loss_s - 1e-9
    if lost.any():
        return float(t[starts[int(np.argmax(lost))]] - t[0])
    return duration_s(t)


def avstd_op_deg(
    t_s: npt.ArrayLike, angle_deg: npt.ArrayLike, *, settle_s: float = OP_SETTLE_S
) -> tuple[float, float]:
    """Mean and standard deviation of the angle from ``settle_s`` after the step to the end (deg).

    Raises ``ValueError`` when the run ends before ``settle_s``.
    """
    t, angle = _arrays(t_s, angle_deg)
    held = angle[t - t[0] >= settle_s - 1e-9]
    if held.size == 0:
        raise ValueError(f"the run ends before {settle_s:g} s: no operating point to measure")
    return float(np.mean(held)), float(np.std(held))


def pearson_corr(x: npt.ArrayLike, y: npt.ArrayLike) -> float:
    """Pearson correlation of two series (e.g. PW and angle of the training data)."""
    a, b = _arrays(x, y)
    a, b = a - a.mean(), b - b.mean()
    denom = float(np.sqrt(np.sum(a * a) * np.sum(b * b)))
    return float(np.sum(a * b) / denom) if denom > 0 else 0.0


def ranks(x: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Ranks 1..n of the values of ``x``, ties given their average rank."""
    (a,) = _arrays(x)
    order = np.argsort(a, kind="stable")
    r = np.empty(a.size, dtype=np.float64)
    r[order] = np.arange(1, a.size + 1, dtype=np.float64)
    values, counts = np.unique(a, return_counts=True)
    for value in values[counts > 1]:
        tied = a == value
        r[tied] = r[tied].mean()
    return r


def spearman_corr(x: npt.ArrayLike, y: npt.ArrayLike) -> float:
    """Spearman rank correlation (Pearson of the average ranks); NaN if one side is constant."""
    a, b = _arrays(x, y)
    ra, rb = ranks(a), ranks(b)
    if np.ptp(ra) == 0 or np.ptp(rb) == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def r2_score(y_true: npt.ArrayLike, y_pred: npt.ArrayLike) -> float:
    """Coefficient of determination 1 - SS_res / SS_tot."""
    y, p = _arrays(y_true, y_pred)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    ss_res = float(np.sum((y - p) ** 2))
    return 1.0 - ss_res / ss_tot if ss_tot > 0 else 0.0


def mse(y_true: npt.ArrayLike, y_pred: npt.ArrayLike) -> float:
    """Mean squared error, in the squared unit of the inputs."""
    y, p = _arrays(y_true, y_pred)
    return float(np.mean((y - p) ** 2))


@dataclass(frozen=True)
class RunMetrics:
    """What the paper reports for one controlled run; ``None`` where NC or not applicable."""

    reference: str
    rmse_deg: float | None
    tec_s: float | None
    avstd_op_deg: tuple[float, float] | None
    duration_s: float

    def to_dict(self) -> dict[str, object]:
        """JSON-ready dict with the keys of ``nmes metrics --json``."""
        d = asdict(self)
        d["avstd_op_deg"] = list(self.avstd_op_deg) if self.avstd_op_deg else None
        return d


def run_metrics(
    reference: str, t_s: npt.ArrayLike, ref_deg: npt.ArrayLike, angle_deg: npt.ArrayLike
) -> RunMetrics:
    """All tracking metrics of one controlled run (SPEC section 6).

    AvStd OP is given for the step reference only, when the run lasts past the settling time.
    """
    t, ref, angle = _arrays(t_s, ref_deg, angle_deg)
    tec = tec_s(t, ref, angle)
    avstd = None
    if reference == "step" and tec is not None and t[-1] - t[0] >= OP_SETTLE_S:
        avstd = avstd_op_deg(t, angle)
    return RunMetrics(
        reference=reference,
        rmse_deg=rmse_deg(ref, angle) if tec is not None else None,
        tec_s=tec,
        avstd_op_deg=avstd,
        duration_s=duration_s(t),
    )
