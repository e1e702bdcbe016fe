"""Recordings stored compactly: one row per chunk, columns packed as little-endian arrays.

Layout of ``RunChunk.data`` for ``n`` samples and the run's columns ``[t_s, ref_deg,
angle_deg, pw_us, *extra]``: ``t_s`` as n float64, then every other column as n float32.
Time keeps float64 so that long runs keep exact sample instants; angles and PW need no more
than float32 (7 significant digits).
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.errors import InvalidError
from backend.models import Run, RunChunk
from nmes.recordings import REQUIRED_COLUMNS, Recording

FloatArray = npt.NDArray[np.float64]
MAX_CHUNK_SAMPLES = 4000
MAX_CHUNKS = 100_000
"""Chunks of one run: numbers 0 to MAX_CHUNKS - 1, a finish report's n_chunks at most this."""
FLOAT32_MAX = float(np.finfo(np.float32).max)
MAX_EXTRA_COLUMNS = 8
EXTRA_NAME = re.compile(r"^[a-z][a-z0-9_]{0,39}$")


@dataclass(frozen=True)
class PackedChunk:
    """A validated chunk ready to store."""

    columns: list[str]
    n_samples: int
    t0_s: float
    t1_s: float
    data: bytes
    digest: str


def validate_columns(
    columns: Mapping[str, npt.ArrayLike], *, pw_upper_us: float,
    max_samples: int = MAX_CHUNK_SAMPLES,
) -> dict[str, FloatArray]:
    """Check a chunk's columns; raises :class:`InvalidError` naming the column and index.

    Required columns first, then the extra ones in the order given.
    """
    extra = [c for c in columns if c not in REQUIRED_COLUMNS]
    if len(extra) > MAX_EXTRA_COLUMNS:
        raise InvalidError(f"at most {MAX_EXTRA_COLUMNS} extra columns, got {len(extra)}")
    for name in extra:
        if not EXTRA_NAME.match(name):
            raise InvalidError(f"extra column name {name!r} must match [a-z][a-z0-9_]* "
                               "(<= 40 chars)")
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        raise InvalidError(f"missing column(s): {', '.join(missing)}")
    arrays = {c: np.asarray(columns[c], dtype=np.float64) for c in [*REQUIRED_COLUMNS, *extra]}
    n = arrays["t_s"].size
    if not 1 <= n <= max_samples:
        raise InvalidError(f"a chunk holds 1 to {max_samples} samples, got {n}")
    for name, arr in arrays.items():
        if arr.ndim != 1 or arr.size != n:
            raise InvalidError(f"column {name} has {arr.size} values, t_s has {n}")
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise InvalidError(f"column {name}[{int(bad[0])}] is not a finite number")
        if name != "t_s":  # stored as float32: a value that would become inf is refused
            big = np.flatnonzero(np.abs(arr) > FLOAT32_MAX)
            if big.size:
                k = int(big[0])
                raise InvalidError(f"column {name}[{k}]={arr[k]:g} is beyond float32's range "
                                   f"(|x| <= {FLOAT32_MAX:.7g})")
    t = arrays["t_s"]
    if t[0] < 0:
        raise InvalidError(f"t_s[0]={t[0]:g} is negative: time runs from the start of the run")
    steps = np.flatnonzero(np.diff(t) <= 0)
    if steps.size:
        k = int(steps[0]) + 1
        raise InvalidError(f"t_s must increase: t_s[{k}]={t[k]:g} <= t_s[{k - 1}]={t[k - 1]:g}")
    pw = arrays["pw_us"]
    out = np.flatnonzero((pw < 0) | (pw > pw_upper_us))
    if out.size:
        k = int(out[0])
        raise InvalidError(f"pw_us[{k}]={pw[k]:g} is outside the run's bounds "
                           f"[0, {pw_upper_us:g}] us")
    return arrays


def pack(arrays: Mapping[str, FloatArray]) -> PackedChunk:
    """Pack validated columns (see the module docstring) with a content digest."""
    names = list(arrays)
    t = np.ascontiguousarray(arrays["t_s"], dtype="<f8")
    parts = [t.tobytes()] + [np.ascontiguousarray(arrays[c], dtype="<f4").tobytes()
                             for c in names if c != "t_s"]
    data = b"".join(parts)
    # the digest covers the stored bytes and the column names: a retry with the same values
    # (even re-serialised differently) matches, anything else does not
    digest = hashlib.sha256(",".join(names).encode() + b"\0" + data).hexdigest()
    return PackedChunk(columns=names, n_samples=int(t.size), t0_s=float(t[0]),
                       t1_s=float(t[-1]), data=data, digest=digest)


def unpack(data: bytes, columns: Sequence[str], n_samples: int) -> dict[str, FloatArray]:
    """Columns of a stored chunk, as float64 arrays."""
    out: dict[str, FloatArray] = {"t_s": np.frombuffer(data, dtype="<f8", count=n_samples)
                                  .astype(np.float64)}
    offset = 8 * n_samples
    for name in columns:
        if name == "t_s":
            continue
        out[name] = np.frombuffer(data, dtype="<f4", count=n_samples, offset=offset) \
            .astype(np.float64)
        offset += 4 * n_samples
    if offset != len(data):
        raise ValueError(f"chunk of {len(data)} bytes does not hold {n_samples} samples of "
                         f"{len(columns)} columns")
    return out


def load_columns(
    db: Session, *, run_id: int, columns: Sequence[str] | None = None,
    layout: Sequence[str] | None = None,
) -> dict[str, FloatArray]:
    """Samples of a run, concatenated in chunk order (empty arrays if none).

    ``columns`` picks the columns wanted, any subset in any order (default: all of them);
    the chunks are always unpacked with the run's stored layout (``Run.columns``), so a
    subset never shifts the offsets. A column the run does not have raises KeyError.
    ``layout``: ``Run.columns`` if the caller has the run loaded (saves reading it).
    """
    if layout is None:
        layout = db.scalar(select(Run.columns).where(Run.id == run_id))
    wanted = list(columns) if columns is not None else list(layout or REQUIRED_COLUMNS)
    rows = db.execute(select(RunChunk.n_samples, RunChunk.data).where(RunChunk.run_id == run_id)
                      .order_by(RunChunk.seq)).all()
    if not rows or not layout:
        return {c: np.zeros(0) for c in wanted}
    missing = [c for c in wanted if c not in layout]
    if missing:
        raise KeyError(f"run {run_id} has no column(s) {', '.join(missing)} (it has "
                       f"{', '.join(layout)})")
    parts = [unpack(r.data, layout, r.n_samples) for r in rows]
    return {c: np.concatenate([p[c] for p in parts]) for c in wanted}


def load_many(
    db: Session, *, runs: Mapping[int, Sequence[str]],
) -> dict[int, dict[str, FloatArray]]:
    """Samples of several runs in one query (``runs`` maps run id to its columns)."""
    if not runs:
        return {}
    rows = db.execute(select(RunChunk.run_id, RunChunk.n_samples, RunChunk.data)
                      .where(RunChunk.run_id.in_(list(runs)))
                      .order_by(RunChunk.run_id, RunChunk.seq)).all()
    parts: dict[int, list[dict[str, FloatArray]]] = {rid: [] for rid in runs}
    for r in rows:
        parts[r.run_id].append(unpack(r.data, runs[r.run_id], r.n_samples))
    return {rid: ({c: np.concatenate([p[c] for p in ps]) for c in runs[rid]} if ps
                  else {c: np.zeros(0) for c in runs[rid]}) for rid, ps in parts.items()}


def to_recording(columns: Mapping[str, FloatArray], *, name: str = "") -> Recording:
    """A :class:`nmes.recordings.Recording` of loaded columns."""
    extra = {c: v for c, v in columns.items() if c not in REQUIRED_COLUMNS}
    return Recording(t_s=columns["t_s"], ref_deg=columns["ref_deg"],
                     angle_deg=columns["angle_deg"], pw_us=columns["pw_us"], extra=extra,
                     name=name)


def decimate(columns: Mapping[str, FloatArray], max_points: int | None) -> dict[str, FloatArray]:
    """Every k-th sample so that at most ``max_points`` remain (the last sample is kept)."""
    n = len(columns["t_s"]) if "t_s" in columns else 0
    if not max_points or n <= max_points:
        return dict(columns)
    step = math.ceil(n / max_points)
    idx = np.arange(0, n, step)
    if idx[-1] != n - 1:
        idx = np.append(idx[: max_points - 1], n - 1)
    return {c: v[idx] for c, v in columns.items()}


def columnar_json(columns: Mapping[str, FloatArray]) -> dict[str, list[float]]:
    """Columns as JSON lists, exact: each stored value (float64 time, float32 samples) is
    written as the shortest decimal of its float64 value, as the CSV export does."""
    return {c: v.tolist() for c, v in columns.items()}
