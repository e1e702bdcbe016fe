"""The recommendation: which of a tuning's candidates the clinician should run (docs/tuning.md).

After the tuner (:func:`nmes.tuning.tune_iga`) and the incumbent rule
(:func:`nmes.tuning.keep_incumbent`), :func:`recommend` decides, with ONE rule for the clinic's
tuning job and the in-silico study (both reach it through :func:`nmes.pipeline.rank_gains`):

- **incumbent**: the patient's best safe run stayed first (the models did not predict a clear
  gain over it): run it again.
- **model**: the model's pick, when *the models agree* it beats the fallback: the members'
  mean predicted RMSE gain over the fallback exceeds :data:`AGREEMENT_Z` times their spread
  (:func:`predicted_gain`). Without a best run so far, the pick is the gain set of lowest
  members' mean simulated RMSE among the tuner's candidates and :data:`PROBE_SETS` sets drawn
  in the tuning's box, of those the models agree on; with one, it is the tuner's best that
  :func:`~nmes.tuning.keep_incumbent` let replace it.
- **fallback**: otherwise, the gains known to be safe and good: the incumbent when the patient
  has one, else :data:`FALLBACK_GAINS` (the protocol's conservative set, the paper's first
  empirical set), which :func:`recommend` appends to the candidates, simulated on the models
  like the others (``source`` :data:`FALLBACK_SOURCE`).

Whether the pick *tracks on the models* (:func:`nmes.metrics.model_tracking` of the members'
mean response, the clinic page's judgement) is stored and said in the reason, not required
(:data:`PICK_NEEDS_TRACKING`). The result's ``settings["recommendation"]`` holds the
candidate's ``index``, the ``kind``, a ``reason`` in a clinician's words, the
``predicted_rmse_deg`` (the members' mean simulated RMSE) and the two judgements of the
model's pick (``models_agree``, ``tracks_on_model``).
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
from nmes.tuning import (
    INCUMBENT_SOURCE,
    Candidate,
    GainBox,
    TuningResult,
    simulated_candidates,
)

FALLBACK_SOURCE = "fallback"
"""``source`` of the protocol's conservative set when :func:`recommend` appends it."""

FALLBACK_GAINS: paper.Gains = paper.EMPIRICAL_GAINS[0]
"""The protocol's conservative gains (the paper's first empirical set, (1, 2, 30, 5)): the first
closed-loop identification segment runs them on every patient (:data:`nmes.trust.TRUST_ANCHORS`)
and they are the trust region's centre; what a first session runs when the models do not vouch
for their own pick."""

AGREEMENT_Z = 1.0
"""The models agree that a gain set beats the fallback when their mean predicted gain in RMSE
is more than this many times their spread (:func:`predicted_gain`). Chosen on the design
seeds (docs/tuning.md, "The recommendation"): "every member predicts a gain" (or all but one)
let through gain sets that oscillated on a HillKnee (2.4x set 1's RMSE), whose members
agreed on the sign but spread by 2-3 deg; 1.0 stopped them and kept the picks that worked."""

PROBE_SETS = 16
"""Gain sets drawn uniformly in the tuning's box and judged on the models beside the tuner's
candidates (every member, reference path): the IGA ranks by its cost, whose PW-variation and
transient terms rank gain sets on the patient worse than the members' simulated RMSE does
(docs/study.md, the ranking check), so the model's pick is chosen from a wider pool by that
RMSE. 16, as measured on the design seeds (docs/tuning.md); simulated with the fallback in
the tuner's own reference pass (:func:`extra_gains`)."""

PROBE_SOURCE = "probe"
"""``source`` of a probe set that became the model's pick (appended to the candidates)."""

PICK_NEEDS_TRACKING = False
"""Whether the model's pick must also track on the models (:func:`tracks_on_model`), besides
the members' agreement, to be recommended. No: on the design seeds the SCI sine tracks on no
model, and the models' pick there still beat set 1 on the plant (docs/tuning.md, "The
recommendation"); the judgement is stored and the reason says it."""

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


def predicted_gain(member_rmse_deg: Sequence[float] | np.ndarray,
                   fallback_rmse_deg: Sequence[float] | np.ndarray) -> float:
    """How much the models' prediction favours a gain set over the fallback, in units of
    their disagreement: (mean of the fallback's members' RMSE - mean of the set's) /
    sqrt(variance over the members of the set's + of the fallback's). -inf when a member
    diverged on either or the RMSE per member is unknown; +-inf for a gain without spread."""
    mine, theirs = np.asarray(member_rmse_deg, float), np.asarray(fallback_rmse_deg, float)
    if mine.size == 0 or mine.shape != theirs.shape or not (
            np.isfinite(mine).all() and np.isfinite(theirs).all()):
        return -math.inf
    gain = float(theirs.mean() - mine.mean())
    spread = float(np.sqrt(mine.var() + theirs.var()))
    if spread == 0.0:
        return math.copysign(math.inf, gain) if gain else 0.0
    return gain / spread


def models_agree(candidate: Candidate, fallback: Candidate, *,
                 z: float = AGREEMENT_Z) -> bool:
    """Whether the models agree that ``candidate`` tracks better than ``fallback``: the
    members' mean predicted gain in RMSE exceeds ``z`` times their spread
    (:func:`predicted_gain`). False when a member diverged on either, or the RMSE per member
    is unknown."""
    return predicted_gain(candidate.member_rmse_deg, fallback.member_rmse_deg) > z


def probe_gains(box: GainBox, seed: int, n: int = PROBE_SETS) -> np.ndarray:
    """``n`` gain sets (n, 4) drawn uniformly in the tuning's box, seeded by its seed."""
    return box.sample(np.random.default_rng(np.random.SeedSequence([int(seed), 29])), n)


def extra_gains(box: GainBox, seed: int, n: int = PROBE_SETS) -> np.ndarray:
    """What :func:`recommend` simulates beside the tuner's candidates when the patient has no
    best run so far: :data:`FALLBACK_GAINS`, then :func:`probe_gains`; passed to
    :func:`nmes.tuning.tune_iga` (``extra_gains``), they share its reference pass."""
    return np.vstack([FALLBACK_GAINS, probe_gains(box, seed, n)])


def _model_pick(candidates: list[Candidate], fallback: Candidate, probes: list[Candidate], *,
                z: float) -> tuple[list[Candidate], int | None]:
    """The candidates (a probe set appended when it is the pick) and the model's pick's index
    (None when the tuner found nothing): of the tuner's candidates and the probe sets, the
    lowest members' mean simulated RMSE among those the models agree beat the fallback; the
    tuner's best when none does."""
    own = [i for i, c in enumerate(candidates) if not c.source]
    if not own:
        return candidates, None
    pool = [(float(np.mean(c.member_rmse_deg)), i, c)
            for i, c in enumerate([*(candidates[i] for i in own), *probes])
            if models_agree(c, fallback, z=z)]
    if not pool:
        return candidates, own[0]
    _, k, best = min(pool, key=lambda p: (p[0], p[1]))
    if k < len(own):
        return candidates, own[k]
    return [*candidates, best], len(candidates)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _gains_text(c: Candidate) -> str:
    a1, a2, ks, beta = c.gains.as_tuple()
    return f"alpha1 {a1:.2f}, alpha2 {a2:.2f}, ks {ks:.1f}, beta {beta:.2f}"


def recommend(result: TuningResult, model: NarxMlp | Sequence[NarxMlp], *, pw0_us: float,
              pw_upper_us: float, duration_s: float | None = None,
              z: float = AGREEMENT_Z, probes: int = PROBE_SETS) -> TuningResult:
    """The tuning with its recommendation (see the module notes), and the fallback among its
    candidates.

    Parameters
    ----------
    result : the tuner's ranked candidates, after :func:`nmes.tuning.keep_incumbent` when the
        patient has a safe run (its ``settings["incumbent"]``).
    model : the ensemble the candidates were simulated on.
    pw0_us, pw_upper_us, duration_s : the controlled run's PW0, upper bound and length.
    z : :data:`AGREEMENT_Z`.
    probes : :data:`PROBE_SETS` (0: the model's pick is among the tuner's candidates only).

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
    if i_fb is not None:
        # later sessions: keep_incumbent chose between the tuner's best and the best run so
        # far (the fallback); the rule only checks that the models agree with a best that won
        fallback = candidates[i_fb]
        i_pick = next((i for i, c in enumerate(candidates) if not c.source), i_fb)
    else:
        # the fallback and the probe sets: simulated in the tuner's reference pass when it
        # was asked to (extra_gains), else here, in one pass
        wanted = extra_gains(result.box, result.seed, probes)
        done = np.asarray([c.gains.as_tuple() for c in result.extra]).reshape(-1, 4)
        sims = ([replace(c, source=PROBE_SOURCE) for c in result.extra]
                if done.shape == wanted.shape and np.allclose(done, wanted, rtol=0, atol=1e-12)
                else simulated_candidates(result, model, wanted, pw0_us=pw0_us,
                                          pw_upper_us=pw_upper_us, duration_s=duration_s,
                                          source=PROBE_SOURCE))
        fallback = replace(sims[0], source=FALLBACK_SOURCE)
        candidates.append(fallback)
        i_fb = len(candidates) - 1
        evaluations += len(sims)
        candidates, picked = _model_pick(candidates, fallback, sims[1:], z=z)
        i_pick = i_fb if picked is None else picked
    pick = candidates[i_pick]
    tracks = tracks_on_model(pick, result) if i_pick != i_fb else False
    agree = models_agree(pick, fallback, z=z) if i_pick != i_fb else False

    if note.get("kept"):
        index, kind = i_fb, "incumbent"
        reason = (f"best run so far ({float(note['recorded_rmse_deg']):.1f} deg recorded): the "
                  f"models do not predict a clear gain over it")
    elif agree and (tracks or not PICK_NEEDS_TRACKING):
        index, kind = i_pick, "model"
        versus = "the best run so far" if fallback.source == INCUMBENT_SOURCE else "set 1"
        reason = (f"tuned gains: predicted {pick.rmse_deg:.1f} deg, the models agree (they "
                  f"predict {fallback.rmse_deg:.1f} deg for {versus}, a gain larger than "
                  f"their disagreement)")
        if not tracks:
            reason += ("; on the models it does not stay within 5 deg of the reference: "
                       "expect loose tracking")
    else:
        index, kind = i_fb, "fallback"
        why = ("the patient's models do not agree that any tuned candidate beats it"
               if not agree else "no tuned candidate tracks on the patient's models")
        if fallback.source == INCUMBENT_SOURCE:
            reason = (f"best run so far ({float(note['recorded_rmse_deg']):.1f} deg recorded): "
                      f"{why}, so the gains that already worked on this patient")
        else:
            reason = (f"the paper's empirical set 1 ({_gains_text(fallback)}): {why}, so the "
                      f"set known to be safe")
    rec = Recommendation(index, kind, reason, _finite(candidates[index].rmse_deg), agree, tracks)
    return replace(result, candidates=candidates, reference_evaluations=evaluations,
                   settings={**result.settings, "recommendation": rec.to_dict()}, extra=[])


def recommended(result: TuningResult) -> Candidate:
    """The recommended candidate of a tuning (:func:`recommend`); its best when the tuning
    carries no recommendation (a bare tuner's result)."""
    rec = result.settings.get("recommendation")
    if isinstance(rec, dict) and isinstance(rec.get("index"), int) \
            and 0 <= rec["index"] < len(result.candidates):
        return result.candidates[rec["index"]]
    return result.best
