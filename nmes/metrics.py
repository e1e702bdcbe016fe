"""Metrics of SPEC sections 4 and 6, as plain functions on arrays.

Tracking metrics take the reference and the knee angle in deg and the sample times in s.
A run in which the leg never came within the tracking band of the reference is "NC" (not
calculated): :func:`tec_s` returns ``None`` and :func:`run_metrics` reports RMSE as ``None`` too.
:func:`model_tracking` judges a *simulated* response (a gain set on the patient's models) the
way the clinic judges a run: the one home of "tracks on the model".
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

from nmes.references import TRANSIENT_S

TRACKING_BAND_DEG = 5.0
LOSS_DURATION_S = 5.0
OP_SETTLE_S = 5.0
IN_BAND_FRACTION = 0.8
"""A simulated response tracks when, after the reference's transient, it is within the band at
least this share of the time (:func:`model_tracking`)."""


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


@dataclass(frozen=True)
class ModelTracking:
    """How a simulated closed-loop response follows the reference (:func:`model_tracking`).

    ``tracks`` is None when there is no response to judge; ``in_band_fraction`` and
    ``model_rmse_deg`` are taken after the reference's transient, ``model_tec_s`` over the
    whole run (None: NC).
    """

    tracks: bool | None
    in_band_fraction: float | None
    model_tec_s: float | None
    model_rmse_deg: float | None

    def to_dict(self) -> dict[str, object]:
        """``{"tracks", "in_band_fraction", "model_tec_s", "model_rmse_deg"}``."""
        return asdict(self)


NO_RESPONSE = ModelTracking(None, None, None, None)
"""What :func:`model_tracking` says when no response is stored."""


def model_tracking(t_s: npt.ArrayLike | None, ref_deg: npt.ArrayLike | None,
                   angle_deg: npt.ArrayLike | None, reference: str) -> ModelTracking:
    """Whether a simulated response tracks the reference, judged as the clinic judges a run.

    After the reference's transient (:data:`nmes.references.TRANSIENT_S`), the simulated knee
    is within :data:`TRACKING_BAND_DEG` at least :data:`IN_BAND_FRACTION` of the time, and
    its TEC covers the whole run (tracking is never lost for :data:`LOSS_DURATION_S`).
    "Came within 5 deg once" (the tuner's ``tracks`` flag) is not enough: a flat 22 deg
    answer to the 10-40 deg sine touches the band twice per period.

    Parameters
    ----------
    t_s, ref_deg : the run's instants (s) and reference (deg); None: nothing to judge.
    angle_deg : the simulated knee angle (deg) on the same instants; None entries or NaN mean
        the model diverged (the response does not track). None, empty or of another length:
        nothing to judge (:data:`NO_RESPONSE`).
    reference : "sine" or "step" (its transient is skipped).
    """
    if angle_deg is None or t_s is None or ref_deg is None:
        return NO_RESPONSE
    t = np.asarray(t_s, dtype=np.float64)
    r = np.asarray(ref_deg, dtype=np.float64)
    a = np.asarray([np.nan if v is None else v for v in angle_deg]
                   if isinstance(angle_deg, list) else angle_deg, dtype=np.float64)
    if t.ndim != 1 or t.size == 0 or a.shape != t.shape or r.shape != t.shape:
        return NO_RESPONSE
    if not np.isfinite(a).all():  # the model diverged
        return ModelTracking(False, 0.0, None, None)
    after = t >= t[0] + TRANSIENT_S.get(reference, 0.0)
    err = np.abs(r[after] - a[after])
    in_band = float(np.mean(err <= TRACKING_BAND_DEG)) if err.size else 0.0
    tec = tec_s(t, r, a)
    whole = tec is not None and tec >= float(t[-1] - t[0]) - 1e-6
    return ModelTracking(bool(whole and in_band >= IN_BAND_FRACTION), in_band, tec,
                         float(np.sqrt(np.mean(err ** 2))) if err.size else None)
