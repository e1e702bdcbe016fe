"""The recommendation: which of a tuning's candidates the clinician should run (docs/tuning.md).

After the tuner (:func:`nmes.tuning.tune_iga`) and the incumbent rule
(:func:`nmes.tuning.keep_incumbent`), :func:`recommend` decides, with ONE rule for the clinic's
tuning job and the in-silico study (both reach it through :func:`nmes.pipeline.rank_gains`):

- **incumbent**: the patient's best safe run stayed first (the models did not predict a clear
  gain over it): run it again.
- **model**: the model's pick (the tuner's candidate of lowest cost) *tracks on the models*
  (:func:`nmes.metrics.model_tracking` of the members' mean response, as the clinic's page
  judges it) and *the models agree* it beats the fallback: every member of the ensemble
  predicts a lower RMSE for it than for the fallback gains, each by at least
  :data:`AGREEMENT_MARGIN` of the fallback's (a relative test: a member biased on every gain
  set still orders them).
- **fallback**: otherwise, the gains known to be safe and good: the incumbent when the patient
  has one, else :data:`FALLBACK_GAINS` (the protocol's conservative set), which
  :func:`recommend` appends to the candidates, simulated on the models like the others
  (``source`` :data:`FALLBACK_SOURCE`).

The result's ``settings["recommendation"]`` holds the candidate's ``index``, the ``kind``, a
``reason`` in a clinician's words, the ``predicted_rmse_deg`` (the members' mean simulated RMSE)
and the two judgements of the model's pick (``models_agree``, ``tracks_on_model``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from nmes import paper
from nmes.metrics import model_tracking
from nmes.narx import NarxMlp
from nmes.tuning import INCUMBENT_SOURCE, Candidate, TuningResult, simulated_candidate

FALLBACK_SOURCE = "fallback"
"""``source`` of the protocol's conservative set when :func:`recommend` appends it."""

FALLBACK_GAINS: paper.Gains = paper.EMPIRICAL_GAINS[0]
"""The protocol's conservative gains (the paper's first empirical set, (1, 2, 30, 5)): the first
closed-loop identification segment runs them on every patient (:data:`nmes.trust.TRUST_ANCHORS`)
and they are the trust region's centre; what a first session runs when the models do not vouch
for their own pick."""

AGREEMENT_MARGIN = 0.0
"""The share of the fallback's simulated RMSE by which every member must predict the model's
pick to beat it for the models to agree (docs/tuning.md, "The recommendation")."""

KINDS = ("model", "incumbent", "fallback")


@dataclass(frozen=True)
class Recommendation:
    """The candidate to run and why (:func:`recommend`); ``to_dict`` is what is stored."""

    index: int
    kind: str
    reason: str
    predicted_rmse_deg: float | None
    models_agree: bool
    tracks_on_model: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready ``settings["recommendation"]``."""
        return asdict(self)


def tracks_on_model(candidate: Candidate, result: TuningResult) -> bool:
    """Whether the candidate's simulated response (the members' mean) tracks the reference,
    judged as the clinic judges a run (:func:`nmes.metrics.model_tracking`)."""
    if candidate.angle_deg.size != result.t_s.size:
        return False
    return bool(model_tracking(result.t_s, result.ref_deg, candidate.angle_deg,
                               result.reference).tracks)


def models_agree(candidate: Candidate, fallback: Candidate, *,
                 margin: float = AGREEMENT_MARGIN) -> bool:
    """Whether every member predicts ``candidate`` to track better than ``fallback``: its
    simulated RMSE below the fallback's on that member by ``margin`` of the fallback's.

    False when a member diverged on either, or the RMSE per member is unknown.
    """
    mine, theirs = np.asarray(candidate.member_rmse_deg), np.asarray(fallback.member_rmse_deg)
    if mine.size == 0 or mine.shape != theirs.shape or not (
            np.isfinite(mine).all() and np.isfinite(theirs).all()):
        return False
    return bool(np.all(mine < (1.0 - margin) * theirs))


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _gains_text(c: Candidate) -> str:
    a1, a2, ks, beta = c.gains.as_tuple()
    return f"alpha1 {a1:.2f}, alpha2 {a2:.2f}, ks {ks:.1f}, beta {beta:.2f}"


def recommend(result: TuningResult, model: NarxMlp | Sequence[NarxMlp], *, pw0_us: float,
              pw_upper_us: float, duration_s: float | None = None,
              margin: float = AGREEMENT_MARGIN) -> TuningResult:
    """The tuning with its recommendation (see the module notes), and the fallback among its
    candidates.

    Parameters
    ----------
    result : the tuner's ranked candidates, after :func:`nmes.tuning.keep_incumbent` when the
        patient has a safe run (its ``settings["incumbent"]``).
    model : the ensemble the candidates were simulated on.
    pw0_us, pw_upper_us, duration_s : the controlled run's PW0, upper bound and length.
    margin : :data:`AGREEMENT_MARGIN`.

    Returns
    -------
    ``result`` with the fallback appended when it is not the incumbent (``source``
    :data:`FALLBACK_SOURCE`), and ``settings["recommendation"]``
    (:meth:`Recommendation.to_dict`).
    """
    candidates = list(result.candidates)
    note = result.settings.get("incumbent") or {}
    evaluations = result.reference_evaluations
    i_fb = next((i for i, c in enumerate(candidates) if c.source == INCUMBENT_SOURCE), None)
    if i_fb is None:
        candidates.append(simulated_candidate(result, model, FALLBACK_GAINS, pw0_us=pw0_us,
                                              pw_upper_us=pw_upper_us, duration_s=duration_s,
                                              source=FALLBACK_SOURCE))
        evaluations += 1
        i_fb = len(candidates) - 1
    fallback = candidates[i_fb]
    own = [i for i, c in enumerate(candidates) if not c.source]
    i_pick = own[0] if own else i_fb
    pick = candidates[i_pick]
    tracks = tracks_on_model(pick, result) if own else False
    agree = models_agree(pick, fallback, margin=margin) if own else False

    if note.get("kept"):
        index, kind = i_fb, "incumbent"
        reason = (f"best run so far ({float(note['recorded_rmse_deg']):.1f} deg recorded): the "
                  f"models do not predict a clear gain over it")
    elif tracks and agree:
        index, kind = i_pick, "model"
        reason = (f"tuned gains: predicted {pick.rmse_deg:.1f} deg, the models agree it tracks "
                  f"better than the fallback ({fallback.rmse_deg:.1f} deg)")
    else:
        index, kind = i_fb, "fallback"
        why = ("the patient's models do not agree that any tuned candidate beats it"
               if tracks else "no tuned candidate tracks on the patient's models")
        if fallback.source == INCUMBENT_SOURCE:
            reason = (f"best run so far ({float(note['recorded_rmse_deg']):.1f} deg recorded): "
                      f"{why}, so the gains that already worked on this patient")
        else:
            reason = (f"the paper's empirical set 1 ({_gains_text(fallback)}): {why}, so the "
                      f"set known to be safe")
    rec = Recommendation(index, kind, reason, _finite(candidates[index].rmse_deg), agree, tracks)
    return replace(result, candidates=candidates, reference_evaluations=evaluations,
                   settings={**result.settings, "recommendation": rec.to_dict()})


def recommended(result: TuningResult) -> Candidate:
    """The recommended candidate of a tuning (:func:`recommend`); its best when the tuning
    carries no recommendation (a bare tuner's result)."""
    rec = result.settings.get("recommendation")
    if isinstance(rec, dict) and isinstance(rec.get("index"), int) \
            and 0 <= rec["index"] < len(result.candidates):
        return result.candidates[rec["index"]]
    return result.best
