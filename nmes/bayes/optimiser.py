"""Safe Bayesian optimisation of one patient's RISE gains for one reference, across sessions.

Evidence: the patient's controlled runs (:class:`RunObservation`: gains, session, RMSE, the
fraction of the run within the tracking band, the fraction at the PW bound), tuned and
empirical alike, and optionally the clinic's other patients of the same condition (the
population prior, for a cold start). Prior: the model-based prediction for the same gains
(:class:`ModelPrior`, from the session's NARX model: :func:`nmes.bayes.prior.model_prior`).
Three GPs (:mod:`nmes.bayes.gp`) learn the residual real - predicted of

- the objective, log RMSE (log: run-to-run spread grows with the RMSE);
- the tracking margin, the fraction of the run within the 5 deg band (0 for an NC run);
- the saturation margin, the fraction of the run at the PW upper bound.

:func:`propose` draws candidates in the **trust region** (gains within ``trust_radius`` box
widths, per gain, of a gain set already run safely on this patient; with none yet, of the
population's safe runs), keeps the **safe** ones (P(in-band fraction < ``in_band_min``) and
P(saturation fraction > ``saturation_max``) both at most ``p_unsafe_max``) and returns the
one with the largest **expected improvement** of log RMSE over the best safe run's posterior
mean (next session). No safe candidate: the best safe run's gains again. See docs/bayes.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.stats import norm

from nmes.bayes.gp import KernelParams, Points, ResidualGp, fit_gp
from nmes.control import RiseGains
from nmes.tuning import DEFAULT_BOX, GAIN_NAMES, GainBox

FloatArray = npt.NDArray[np.float64]

RMSE_FLOOR_DEG, RMSE_CEIL_DEG = 0.5, 90.0
"""RMSEs (real or predicted) are clipped to this range before the log: a diverged simulation
counts as 90 deg, not infinity."""
RMSE_CENTRE = math.log(5.0)
INTERVAL_Z = 1.645
"""Half-width of the reported 90 % credible intervals, in posterior standard deviations."""
FRACTION_CENTRE = 0.5

RMSE_KERNEL = KernelParams(lengthscale=0.3, population_sd=0.3, patient_sd=0.3, offset_sd=0.3,
                           session_sd=0.1, session_scale=3.0, slope_sd=0.5, noise_sd=0.1)
"""Objective GP (log RMSE): residual amplitudes of about 30 % of the RMSE, run-to-run noise
10 % (the spread of repeated runs of one gain set on the virtual knee, docs/bayes.md)."""
MARGIN_KERNEL = KernelParams(lengthscale=0.3, population_sd=0.15, patient_sd=0.15,
                             offset_sd=0.15, session_sd=0.05, session_scale=3.0, slope_sd=0.3,
                             noise_sd=0.05)
"""Safety-margin GPs (fractions of the run, 0-1)."""


@dataclass(frozen=True)
class SafetySettings:
    """Thresholds of the safe set and the trust region (docs/bayes.md).

    Attributes
    ----------
    in_band_min : a run is unsafe (lost or never had tracking) when less of it than this lies
        within the 5 deg band; an NC run has 0.
    saturation_max : a run rides the PW bound when more of it than this is at the bound.
    p_unsafe_max : a candidate is proposed only if each of the two probabilities is at most this.
    trust_radius : L-infinity radius, in box widths, around gain sets already run safely.
    """

    in_band_min: float = 0.15
    saturation_max: float = 0.5
    p_unsafe_max: float = 0.05
    trust_radius: float = 0.2

    def __post_init__(self) -> None:
        for name in ("in_band_min", "saturation_max", "p_unsafe_max", "trust_radius"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v < 1):
                raise ValueError(f"SafetySettings.{name} must lie in (0, 1), got {v!r}")


@dataclass(frozen=True)
class RunObservation:
    """One controlled run as evidence: what was run and what it gave.

    Attributes
    ----------
    gains : (alpha1, alpha2, ks, beta).
    session_index : the session (0-based) the run belongs to.
    rmse_deg : RMSE of the run (deg), computed also for an NC run.
    in_band_fraction : fraction of the samples within the tracking band (0 if NC).
    pw_saturation_fraction : fraction of the samples at the PW upper bound.
    patient : "" for this patient, an identifier for the clinic's other patients.
    gain_set : "tuned", "empirical" or "proposal" (for the record; all count as evidence).
    """

    gains: tuple[float, float, float, float]
    session_index: int
    rmse_deg: float
    in_band_fraction: float
    pw_saturation_fraction: float
    patient: str = ""
    gain_set: str = "tuned"

    def __post_init__(self) -> None:
        RiseGains(*self.gains)  # raises on a non-positive or non-finite gain
        if not (math.isfinite(self.rmse_deg) and self.rmse_deg >= 0):
            raise ValueError(f"rmse_deg must be finite and >= 0, got {self.rmse_deg!r}")
        for name in ("in_band_fraction", "pw_saturation_fraction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 1):
                raise ValueError(f"{name} must lie in [0, 1], got {v!r}")
        if self.session_index < 0:
            raise ValueError(f"session_index must be >= 0, got {self.session_index}")

    def safe(self, safety: SafetySettings) -> bool:
        """Whether the run tracked (in band long enough) without riding the PW bound."""
        return (self.in_band_fraction >= safety.in_band_min
                and self.pw_saturation_fraction <= safety.saturation_max)


@dataclass(frozen=True)
class ModelPrior:
    """The model's predictions at n gain sets (same fields as a :class:`RunObservation`).

    ``rmse_log_sd`` is the model's predictive standard deviation of log RMSE (an ensemble's
    spread), or None when the model gives no uncertainty.
    """

    rmse_deg: FloatArray
    in_band_fraction: FloatArray
    pw_saturation_fraction: FloatArray
    rmse_log_sd: FloatArray | None = None


PriorFn = Callable[[FloatArray], ModelPrior]
"""Gains (n, 4) -> the model's predictions there."""


@dataclass(frozen=True)
class Assessment:
    """The fitted GPs' judgement of one given gain set (e.g. the model's best), next session.

    Attributes
    ----------
    gains : the gain set assessed.
    expected_rmse_deg : exp of the posterior mean of log RMSE (the median).
    rmse_interval_deg : its 90 % credible interval (latent, without run-to-run noise).
    model_rmse_deg : the model's own prediction (the prior).
    p_nc, p_saturation : P(in-band fraction < ``in_band_min``), P(saturation > ``saturation_max``).
    in_trust_region : within ``trust_radius`` of a gain set run safely on this patient (or, with
        none yet, of the population's safe runs).
    safe : in the trust region and both probabilities at most ``p_unsafe_max``.
    runs_near : this patient's runs (any outcome) within ``trust_radius`` of the gains: how much
        of the estimate rests on the patient's own evidence nearby rather than on the model.
    p_proposal_better : P(the proposal's RMSE is below this gain set's), next session, from
        the two posteriors of log RMSE taken as independent (their correlation, high for
        nearby gains, is ignored: the probability is pulled towards 0.5, the cautious side).
    """

    gains: RiseGains
    expected_rmse_deg: float
    rmse_interval_deg: tuple[float, float]
    model_rmse_deg: float
    p_nc: float
    p_saturation: float
    in_trust_region: bool
    safe: bool
    runs_near: int
    p_proposal_better: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {"gains": dict(zip(GAIN_NAMES, self.gains.as_tuple(), strict=True)),
                "expected_rmse_deg": self.expected_rmse_deg,
                "rmse_interval_deg": list(self.rmse_interval_deg),
                "model_rmse_deg": self.model_rmse_deg, "p_nc": self.p_nc,
                "p_saturation": self.p_saturation, "in_trust_region": self.in_trust_region,
                "safe": self.safe, "runs_near": self.runs_near,
                "p_proposal_better": self.p_proposal_better}


@dataclass(frozen=True)
class Proposal:
    """The optimiser's gain set for the next run, and what it rests on.

    ``source`` is "acquisition" (the safe candidate of largest expected improvement) or
    "best_observed" (no safe candidate improved: the best safe run's gains again).
    ``expected_rmse_deg`` is exp of the posterior mean of log RMSE (the median),
    ``rmse_interval_deg`` its 90 % credible interval (latent, without run-to-run noise).
    ``runs_near`` counts this patient's runs within the trust radius of the gains;
    ``centred_on_own`` says whether the trust region is centred on this patient's safe runs
    (False: on the population's, a cold start); ``assessments`` judges the gain sets passed as
    ``assess`` (same GPs, same session).
    """

    gains: RiseGains
    source: str
    expected_rmse_deg: float
    rmse_interval_deg: tuple[float, float]
    model_rmse_deg: float
    p_nc: float
    p_saturation: float
    expected_improvement: float
    own_runs: int
    population_runs: int
    candidates: int
    safe_candidates: int
    elapsed_s: float
    settings: dict[str, Any] = field(default_factory=dict)
    runs_near: int = 0
    centred_on_own: bool = True
    assessments: tuple[Assessment, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {
            "gains": dict(zip(GAIN_NAMES, self.gains.as_tuple(), strict=True)),
            "source": self.source, "expected_rmse_deg": self.expected_rmse_deg,
            "rmse_interval_deg": list(self.rmse_interval_deg),
            "model_rmse_deg": self.model_rmse_deg, "p_nc": self.p_nc,
            "p_saturation": self.p_saturation,
            "expected_improvement": self.expected_improvement, "own_runs": self.own_runs,
            "population_runs": self.population_runs, "candidates": self.candidates,
            "safe_candidates": self.safe_candidates, "elapsed_s": self.elapsed_s,
            "settings": self.settings, "runs_near": self.runs_near,
            "centred_on_own": self.centred_on_own,
            "assessments": [a.to_dict() for a in self.assessments],
        }


def scale(gains: npt.ArrayLike, box: GainBox) -> FloatArray:
    """Gains (n, 4) in box widths: 0 at the lower and 1 at the upper bounds."""
    return np.asarray((np.atleast_2d(np.asarray(gains, float)) - box.lo) / box.width)


def unscale(z: npt.ArrayLike, box: GainBox) -> FloatArray:
    """Inverse of :func:`scale`."""
    return np.asarray(box.lo + np.atleast_2d(np.asarray(z, float)) * box.width)


def in_trust_region(z: FloatArray, centres: FloatArray, radius: float) -> npt.NDArray[np.bool_]:
    """Whether each row of ``z`` lies within ``radius`` (L-infinity) of a row of ``centres``."""
    if centres.shape[0] == 0:
        return np.zeros(z.shape[0], dtype=bool)
    dist = np.max(np.abs(z[:, None, :] - centres[None, :, :]), axis=2)
    return np.asarray(np.min(dist, axis=1) <= radius + 1e-12)


def _log_rmse(rmse_deg: npt.ArrayLike) -> FloatArray:
    return np.log(np.clip(np.nan_to_num(np.asarray(rmse_deg, float), nan=RMSE_CEIL_DEG),
                          RMSE_FLOOR_DEG, RMSE_CEIL_DEG))


@dataclass
class _Models:
    """The three fitted GPs and the inputs' builder for new points."""

    rmse: ResidualGp
    in_band: ResidualGp
    saturation: ResidualGp


def _points(z: FloatArray, session: FloatArray, patient: npt.NDArray[np.int64],
            centred: FloatArray, sd: FloatArray | None) -> Points:
    return Points(z, session, patient, centred, np.zeros(z.shape[0]) if sd is None else sd)


def _fit(obs: Sequence[RunObservation], prior: ModelPrior, box: GainBox) -> _Models:
    patients = {p: i for i, p in enumerate(dict.fromkeys(["", *(o.patient for o in obs)]))}
    z = scale(np.array([o.gains for o in obs]).reshape(-1, 4), box)
    s = np.array([o.session_index for o in obs], float)
    pid = np.array([patients[o.patient] for o in obs], dtype=np.int64)
    m_rmse = _log_rmse(prior.rmse_deg)
    y_rmse = _log_rmse([o.rmse_deg for o in obs])
    y_band = np.array([o.in_band_fraction for o in obs], float)
    y_sat = np.array([o.pw_saturation_fraction for o in obs], float)
    return _Models(
        rmse=fit_gp(_points(z, s, pid, m_rmse - RMSE_CENTRE, prior.rmse_log_sd), y_rmse,
                    m_rmse, RMSE_KERNEL),
        in_band=fit_gp(_points(z, s, pid, prior.in_band_fraction - FRACTION_CENTRE, None),
                       y_band, prior.in_band_fraction, MARGIN_KERNEL, select=False),
        saturation=fit_gp(_points(z, s, pid, prior.pw_saturation_fraction - FRACTION_CENTRE,
                                  None), y_sat, prior.pw_saturation_fraction, MARGIN_KERNEL,
                          select=False),
    )


@dataclass
class _Posterior:
    rmse_mean: FloatArray
    rmse_sd: FloatArray
    p_nc: FloatArray
    p_sat: FloatArray
    model_rmse_deg: FloatArray


def _posterior(models: _Models, z: FloatArray, session_index: int, prior: ModelPrior,
               safety: SafetySettings) -> _Posterior:
    n = z.shape[0]
    s, own = np.full(n, float(session_index)), np.zeros(n, dtype=np.int64)
    m_rmse = _log_rmse(prior.rmse_deg)
    mu, sd = models.rmse.predict(_points(z, s, own, m_rmse - RMSE_CENTRE, prior.rmse_log_sd),
                                 m_rmse)
    b_mu, b_sd = models.in_band.predict(
        _points(z, s, own, prior.in_band_fraction - FRACTION_CENTRE, None),
        prior.in_band_fraction)
    s_mu, s_sd = models.saturation.predict(
        _points(z, s, own, prior.pw_saturation_fraction - FRACTION_CENTRE, None),
        prior.pw_saturation_fraction)
    return _Posterior(mu, sd, norm.cdf((safety.in_band_min - b_mu) / b_sd),
                      norm.sf((safety.saturation_max - s_mu) / s_sd),
                      np.asarray(prior.rmse_deg, float))


def expected_improvement(mean: FloatArray, sd: FloatArray, incumbent: float,
                         xi: float = 0.01) -> FloatArray:
    """EI of minimisation below ``incumbent - xi`` for a Gaussian posterior (mean, sd)."""
    gap = incumbent - xi - mean
    u = gap / sd
    return np.asarray(gap * norm.cdf(u) + sd * norm.pdf(u))


def _subset(prior: ModelPrior, idx: slice | npt.NDArray[np.int64]) -> ModelPrior:
    sd = None if prior.rmse_log_sd is None else np.asarray(prior.rmse_log_sd)[idx]
    return ModelPrior(np.asarray(prior.rmse_deg)[idx], np.asarray(prior.in_band_fraction)[idx],
                      np.asarray(prior.pw_saturation_fraction)[idx], sd)


def _candidates(centres: FloatArray, extra: FloatArray, radius: float, n: int,
                rng: np.random.Generator) -> FloatArray:
    """``n`` points uniform in the trust region's boxes (clipped to [0, 1]^4), the centres
    themselves and the ``extra`` points that lie in the region."""
    pick = centres[rng.integers(0, centres.shape[0], n)]
    z = np.clip(pick + rng.uniform(-radius, radius, (n, 4)), 0.0, 1.0)
    z = np.vstack((z, np.clip(centres, 0.0, 1.0), extra.reshape(-1, 4)))
    return z[in_trust_region(z, centres, radius)]


def propose(
    observations: Sequence[RunObservation], prior: PriorFn, *, session_index: int,
    box: GainBox = DEFAULT_BOX, population: Sequence[RunObservation] = (),
    safety: SafetySettings | None = None, model_candidates: npt.ArrayLike | None = None,
    n_candidates: int = 384, seed: int = 0, assess: npt.ArrayLike | None = None,
) -> Proposal:
    """The next gain set for this patient and reference (module notes; docs/bayes.md).

    Parameters
    ----------
    observations : this patient's runs of the reference (``patient`` ignored: all are own).
    prior : the model's predictions for gains (n, 4), e.g. :func:`nmes.bayes.prior.model_prior`.
    session_index : the session the proposal is for (the GP predicts there).
    box : the tuning box; candidates stay in it, inputs are scaled to it.
    population : runs of the reference by the clinic's other patients of the same condition
        (each with its ``patient`` identifier): a population prior, for a cold start.
    safety : thresholds (:class:`SafetySettings`).
    model_candidates : (k, 4) gain sets to consider as well, e.g. the IGA's best on the model;
        kept only inside the trust region.
    n_candidates : random candidates of the first pass (a second pass adds n / 3 around the
        best 8).
    seed : the candidates' random draws.
    assess : (k, 4) gain sets to judge with the same GPs (:class:`Assessment`, e.g. the
        model's best), returned in ``Proposal.assessments`` in the same order.

    Raises
    ------
    ValueError
        If neither this patient nor the population has a safe run to centre the trust region
        on (then the caller tunes on the model alone).
    """
    started = time.perf_counter()
    safety = safety or SafetySettings()
    own = [RunObservation(o.gains, o.session_index, o.rmse_deg, o.in_band_fraction,
                          o.pw_saturation_fraction, "", o.gain_set) for o in observations]
    pop = [o for o in population if o.patient != ""]
    obs = own + pop
    safe_src = [o for o in own if o.safe(safety)] or [o for o in pop if o.safe(safety)]
    if not safe_src:
        raise ValueError("no safe run of this patient or the population to start from")
    rng = np.random.default_rng(seed)
    centres = scale(np.array([o.gains for o in safe_src]), box)
    extra = (np.zeros((0, 4)) if model_candidates is None
             else scale(np.asarray(model_candidates, float).reshape(-1, 4), box))
    z1 = _candidates(centres, extra, safety.trust_radius, n_candidates, rng)
    z_obs = scale(np.array([o.gains for o in obs]), box)
    prior_all = prior(unscale(np.vstack((z_obs, z1)), box))
    n_obs = len(obs)
    models = _fit(obs, _subset(prior_all, slice(0, n_obs)), box)
    # incumbent: the best posterior mean (next session) at the runs the region is centred on
    i_src = np.array([obs.index(o) for o in safe_src], dtype=np.int64)
    at_src = _posterior(models, z_obs[i_src], session_index, _subset(prior_all, i_src), safety)
    incumbent = float(np.min(at_src.rmse_mean))
    post = _posterior(models, z1, session_index, _subset(prior_all, slice(n_obs, None)), safety)
    z, post = _refine(z1, post, models, prior, centres, incumbent, session_index, box,
                      safety, n_candidates // 3, rng)
    safe = (post.p_nc <= safety.p_unsafe_max) & (post.p_sat <= safety.p_unsafe_max)
    ei = expected_improvement(post.rmse_mean, post.rmse_sd, incumbent)
    if np.any(safe):
        i = int(np.flatnonzero(safe)[np.argmax(ei[safe])])
        source, gains = "acquisition", box.reflect(unscale(z[i], box))[0]
        mu, sd, p_nc, p_sat = post.rmse_mean[i], post.rmse_sd[i], post.p_nc[i], post.p_sat[i]
        model_rmse, improvement = post.model_rmse_deg[i], ei[i]
    else:  # nothing safe to try: the best safe run again (its posterior, next session)
        j = int(np.argmin(at_src.rmse_mean))
        source, gains = "best_observed", np.array(safe_src[j].gains)
        mu, sd, p_nc, p_sat = (at_src.rmse_mean[j], at_src.rmse_sd[j], at_src.p_nc[j],
                               at_src.p_sat[j])
        model_rmse, improvement = at_src.model_rmse_deg[j], 0.0
    z_own = scale(np.array([o.gains for o in own]).reshape(-1, 4), box)
    assessments = () if assess is None else _assess(
        models, prior, np.asarray(assess, float).reshape(-1, 4), centres, z_own,
        session_index, box, safety, picked=(float(mu), float(sd)))
    return Proposal(
        gains=RiseGains(*(float(v) for v in gains)), source=source,
        expected_rmse_deg=math.exp(mu),
        rmse_interval_deg=_interval_deg(mu, sd),
        model_rmse_deg=float(model_rmse), p_nc=float(p_nc), p_saturation=float(p_sat),
        expected_improvement=float(improvement), own_runs=len(own), population_runs=len(pop),
        candidates=int(z.shape[0]), safe_candidates=int(np.sum(safe)),
        elapsed_s=time.perf_counter() - started,
        settings={"trust_radius": safety.trust_radius, "in_band_min": safety.in_band_min,
                  "saturation_max": safety.saturation_max,
                  "p_unsafe_max": safety.p_unsafe_max, "acquisition": "expected_improvement",
                  "lengthscale": models.rmse.params.lengthscale},
        runs_near=_runs_near(scale(np.atleast_2d(gains), box), z_own, safety.trust_radius)[0],
        centred_on_own=safe_src[0].patient == "", assessments=assessments,
    )


def _interval_deg(mu: float, sd: float) -> tuple[float, float]:
    """The 90 % credible interval of the RMSE (deg) of a log-RMSE posterior (mu, sd)."""
    return math.exp(mu - INTERVAL_Z * sd), math.exp(mu + INTERVAL_Z * sd)


def _runs_near(z: FloatArray, z_own: FloatArray, radius: float) -> list[int]:
    """Per row of ``z``, the own runs within ``radius`` (L-infinity, box widths)."""
    if z_own.shape[0] == 0:
        return [0] * z.shape[0]
    dist = np.max(np.abs(z[:, None, :] - z_own[None, :, :]), axis=2)
    return [int(n) for n in np.sum(dist <= radius + 1e-12, axis=1)]


def _assess(models: _Models, prior: PriorFn, gains: FloatArray, centres: FloatArray,
            z_own: FloatArray, session_index: int, box: GainBox, safety: SafetySettings,
            picked: tuple[float, float]) -> tuple[Assessment, ...]:
    """The fitted GPs' judgement of the gain sets ``gains`` (n, 4), next session, against the
    proposal's posterior ``picked`` (mean, sd of log RMSE)."""
    if gains.shape[0] == 0:
        return ()
    z = scale(gains, box)
    post = _posterior(models, z, session_index, prior(gains), safety)
    inside = in_trust_region(z, centres, safety.trust_radius)
    near = _runs_near(z, z_own, safety.trust_radius)
    out = []
    for i in range(z.shape[0]):
        mu, sd = float(post.rmse_mean[i]), float(post.rmse_sd[i])
        ok = bool(inside[i] and post.p_nc[i] <= safety.p_unsafe_max
                  and post.p_sat[i] <= safety.p_unsafe_max)
        out.append(Assessment(
            RiseGains(*(float(v) for v in gains[i])), math.exp(mu),
            _interval_deg(mu, sd),
            float(post.model_rmse_deg[i]), float(post.p_nc[i]), float(post.p_sat[i]),
            bool(inside[i]), ok, near[i],
            float(norm.cdf((mu - picked[0]) / math.hypot(sd, picked[1])))))
    return tuple(out)


PROPOSAL_OVER_MODEL_P = 0.8
"""The proposal replaces the model's best (the IGA's pick on the session's model) only when the
GPs give it at least this probability of a lower RMSE: a run is a patient's therapy, and
exploratory proposals cost runs in the paired study (docs/bayes.md)."""


def proposal_preferred(proposal: Proposal) -> bool:
    """Whether ``proposal`` should be run instead of the model's best, its first assessed gain
    set (``assess`` of :func:`propose`; none assessed: nothing to compare, the proposal
    stands): :data:`PROPOSAL_OVER_MODEL_P`.

    The model's best judged unsafe on the patient's runs is not a reason on its own: on the
    design family (VirtualKnee) the 7 proposals run for that reason alone were all worse than
    the model's best in the paired sessions (docs/bayes.md); the page shows P(rides the PW
    bound) of both, and the bridge's rules hold whatever is run.
    """
    p_better = proposal.assessments[0].p_proposal_better if proposal.assessments else None
    return p_better is None or p_better >= PROPOSAL_OVER_MODEL_P


REFINE_TOP = 8


def _refine(z: FloatArray, post: _Posterior, models: _Models, prior: PriorFn,
            centres: FloatArray, incumbent: float, session_index: int, box: GainBox,
            safety: SafetySettings, n: int, rng: np.random.Generator
            ) -> tuple[FloatArray, _Posterior]:
    """Second pass: ``n`` candidates around the best :data:`REFINE_TOP` safe ones (a quarter
    of the trust radius), still inside the trust region; both passes returned together."""
    safe = (post.p_nc <= safety.p_unsafe_max) & (post.p_sat <= safety.p_unsafe_max)
    if n < 1 or not np.any(safe):
        return z, post
    ei = np.where(safe, expected_improvement(post.rmse_mean, post.rmse_sd, incumbent), -1.0)
    top = z[np.argsort(-ei)[:REFINE_TOP]]
    pick = top[rng.integers(0, top.shape[0], n)]
    z2 = np.clip(pick + rng.uniform(-1, 1, (n, 4)) * safety.trust_radius / 4, 0.0, 1.0)
    z2 = z2[in_trust_region(z2, centres, safety.trust_radius)]
    if z2.shape[0] == 0:
        return z, post
    p2 = _posterior(models, z2, session_index, prior(unscale(z2, box)), safety)
    both = _Posterior(*(np.concatenate((a, b)) for a, b in zip(
        (post.rmse_mean, post.rmse_sd, post.p_nc, post.p_sat, post.model_rmse_deg),
        (p2.rmse_mean, p2.rmse_sd, p2.p_nc, p2.p_sat, p2.model_rmse_deg), strict=True)))
    return np.vstack((z, z2)), both
