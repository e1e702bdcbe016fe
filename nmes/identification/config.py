"""Identification configurations: the paper's network and the project's default."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

Objective = Literal["one_step", "free_run"]
OBJECTIVES: tuple[str, ...] = ("one_step", "free_run")


@dataclass(frozen=True)
class IdentificationConfig:
    """How a NARX model is built and trained.

    Attributes
    ----------
    name : label stored with the model.
    pw_lags, angle_lags : m and n of the regressors [PW(k-1..k-m), theta(k-1..k-n)].
    hidden_units : tanh units of the single hidden layer.
    ts_s : the model's sample time (s); recordings are resampled to it.
    residual : predict theta(k) - theta(k-1) instead of theta(k).
    objective : ``"one_step"`` (series-parallel: the paper) or ``"free_run"`` (simulation error
        over windows, back-propagated through time, after a one-step warm start).
    max_epochs : L-BFGS outer steps for ``one_step``; passes over the windows for ``free_run``.
    lbfgs_iter : L-BFGS iterations per outer step.
    weight_decay : L2 penalty on the weights (standardised units).
    window_samples : length of a free-run training window (model samples).
    window_stride : a window starts every ``window_stride`` samples.
    windows_per_epoch : at most this many windows (drawn at random) per pass, so that the cost
        of a pass does not grow with the amount of past data.
    batch_windows : windows per Adam step.
    learning_rate : Adam step size for ``free_run``.
    noise_std_deg : Gaussian noise added to the measured angle regressors during training.
    val_fraction : the newest part of the training data kept for early stopping (``free_run``).
    patience : passes without improvement of the validation free-run error before stopping.
    time_input : append the run time of the predicted sample (s) to the regressors (a proxy
        for fatigue, which makes the PW-angle relation drift within a run).
    monotone_pw : constrain the network so that its output never falls as a PW regressor
        rises (more stimulation, more extension), inside and outside the training range.
    rest_anchor_s : length (s) of synthetic rest segments added to the training data (not to
        validation): PW 0 us and PW half the lowest PW of the data, each with the leg at rest
        (0 deg). No stimulation, or stimulation below the threshold, leaves the leg at rest.
        0 adds none.
    restarts : networks trained from successive initial weights of the seeded stream; the one
        with the lowest validation loss is kept (needs ``val_fraction`` > 0 to choose).
    """

    name: str
    pw_lags: int = 1
    angle_lags: int = 1
    hidden_units: int = 250
    ts_s: float = 0.02
    residual: bool = False
    objective: Objective = "one_step"
    max_epochs: int = 30
    lbfgs_iter: int = 20
    weight_decay: float = 0.0
    window_samples: int = 100
    window_stride: int = 5
    windows_per_epoch: int = 2048
    batch_windows: int = 256
    learning_rate: float = 3e-3
    noise_std_deg: float = 0.0
    val_fraction: float = 0.15
    patience: int = 15
    time_input: bool = False
    monotone_pw: bool = False
    rest_anchor_s: float = 0.0
    restarts: int = 1

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}, "
                             f"got {self.objective!r}")
        positive = ("pw_lags", "angle_lags", "hidden_units", "max_epochs", "lbfgs_iter",
                    "window_samples", "window_stride", "windows_per_epoch", "batch_windows",
                    "patience", "restarts")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.ts_s <= 0 or self.learning_rate <= 0:
            raise ValueError("ts_s and learning_rate must be positive")
        if self.weight_decay < 0 or self.noise_std_deg < 0 or self.rest_anchor_s < 0:
            raise ValueError("weight_decay, noise_std_deg and rest_anchor_s must not be "
                             "negative")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")

    @property
    def max_lag(self) -> int:
        """max(m, n)."""
        return max(self.pw_lags, self.angle_lags)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of every field."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> IdentificationConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown configuration field(s): {', '.join(sorted(unknown))}")
        return cls(**data)


PAPER = IdentificationConfig(name="paper", max_epochs=8)
"""SPEC section 4: 2-250-1 tanh MLP, m = n = 1, one step ahead, trained full batch by L-BFGS.

Eight outer L-BFGS steps of 20 iterations: on the study's recordings the one-step loss stops
improving (to 3 digits) after about five."""

DEFAULT = IdentificationConfig(
    name="default", pw_lags=6, angle_lags=3, hidden_units=32, residual=False,
    objective="free_run", max_epochs=40, weight_decay=1e-4, windows_per_epoch=256,
    batch_windows=128,
)
"""Chosen by measurement for free-run and closed-loop use; see docs/identification.md.

Six PW lags (120 ms) cover the electromechanical delay (50-100 ms) and part of the activation
lag; with two (the previous default) the model cannot see a delay of more than 40 ms. Over five
seeds this was better on the study's recordings and in closed loop on the virtual knee."""

CONFIGS: dict[str, IdentificationConfig] = {c.name: c for c in (PAPER, DEFAULT)}


def resolve_config(config: str | IdentificationConfig) -> IdentificationConfig:
    """A configuration by name (``CONFIGS``) or as given."""
    if isinstance(config, IdentificationConfig):
        return config
    try:
        return CONFIGS[config]
    except KeyError:
        raise ValueError(f"unknown identification configuration {config!r}; known: "
                         f"{', '.join(CONFIGS)}") from None
