"""Trained models, their serialisation and their evaluation report."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nmes.identification.config import IdentificationConfig
from nmes.narx import NarxMlp

MAGIC = b"NMES-NARX\n"
FORMAT_VERSION = 1
_ARRAY_FIELDS = ("w1", "b1", "w2", "x_mean", "x_std")


@dataclass
class IdentificationReport:
    """The paper's Table 4 and what it lacks (SPEC section 4), for one trained model.

    Attributes
    ----------
    corr_pw_angle : Pearson correlation of PW and angle in the training data.
    one_step : ``r2``, ``rmse_deg`` and ``mse`` (deg^2) one step ahead on the test data.
    free_run : ``r2`` and ``rmse_deg`` of the model simulated in parallel on the test data.
    persistence : ``rmse_deg`` of theta_hat(k) = theta(k-1) on the same test samples.
    per_recording : free-run RMSE (deg) and angle std (deg) per test recording.
    """

    corr_pw_angle: float
    one_step: dict[str, float]
    free_run: dict[str, float]
    persistence: dict[str, float]
    per_recording: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (keys of ``nmes identify --json`` plus ``per_recording``)."""
        return {"corr_pw_angle": self.corr_pw_angle, "one_step": dict(self.one_step),
                "free_run": dict(self.free_run), "persistence": dict(self.persistence),
                "per_recording": [dict(r) for r in self.per_recording]}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> IdentificationReport:
        """Inverse of :meth:`to_dict`."""
        return cls(float(data["corr_pw_angle"]), dict(data["one_step"]),
                   dict(data["free_run"]), dict(data["persistence"]),
                   list(data.get("per_recording", [])))


@dataclass
class TrainedModel:
    """A trained NARX model with what is needed to reproduce and audit it."""

    narx: NarxMlp
    config: IdentificationConfig
    seed: int
    recording_ids: list[str]
    train_s: float
    report: IdentificationReport | None = None

    def to_bytes(self) -> bytes:
        """Serialise weights, normalisation, configuration, seed and recording ids.

        A magic line, a SHA-256 of the payload, then JSON (floats written by ``repr``, which
        round-trips float64 exactly), so a reloaded model predicts identically.
        """
        narx = {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                for k, v in self.narx.to_arrays().items()}
        payload = json.dumps({
            "format_version": FORMAT_VERSION, "narx": narx, "config": self.config.to_dict(),
            "seed": self.seed, "recording_ids": list(self.recording_ids),
            "train_s": self.train_s,
            "report": self.report.to_dict() if self.report is not None else None,
        }, sort_keys=True).encode("utf-8")
        return MAGIC + hashlib.sha256(payload).hexdigest().encode("ascii") + b"\n" + payload

    @classmethod
    def from_bytes(cls, data: bytes) -> TrainedModel:
        """Load a model written by :meth:`to_bytes`.

        Raises
        ------
        ValueError
            If the bytes are not such a model, are truncated or corrupted (checksum), or come
            from an unknown format version.
        """
        if not isinstance(data, bytes | bytearray) or not bytes(data).startswith(MAGIC):
            raise ValueError("not an NMES NARX model: the file does not start with "
                             f"{MAGIC.strip().decode()!r}")
        digest, _, payload = bytes(data)[len(MAGIC):].partition(b"\n")
        if hashlib.sha256(payload).hexdigest().encode("ascii") != digest:
            raise ValueError("corrupted NMES NARX model: the checksum does not match the "
                             "content (truncated or modified file)")
        try:
            doc = json.loads(payload.decode("utf-8"))
            version = doc["format_version"]
            if version != FORMAT_VERSION:
                raise ValueError(f"unsupported NMES NARX model format version {version}; "
                                 f"this build reads version {FORMAT_VERSION}")
            return cls(
                narx=_narx_from_dict(doc["narx"]),
                config=IdentificationConfig.from_dict(doc["config"]),
                seed=int(doc["seed"]), recording_ids=[str(r) for r in doc["recording_ids"]],
                train_s=float(doc["train_s"]),
                report=(IdentificationReport.from_dict(doc["report"])
                        if doc["report"] is not None else None),
            )
        except (KeyError, TypeError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"malformed NMES NARX model: {exc!r}") from None


def _narx_from_dict(d: dict[str, Any]) -> NarxMlp:
    arrays = {k: np.asarray(d[k], dtype=np.float64) for k in _ARRAY_FIELDS}
    return NarxMlp(
        pw_lags=int(d["pw_lags"]), angle_lags=int(d["angle_lags"]), ts_s=float(d["ts_s"]),
        b2=float(d["b2"]), y_mean=float(d["y_mean"]), y_std=float(d["y_std"]),
        residual=bool(d["residual"]), time_input=bool(d.get("time_input", False)), **arrays,
    )
