"""The tuner's trust region: where in SPEC 5's box a patient's gains may be searched.

An identified model is trusted only near the data it was trained on: a gain set far from
everything the patient has run is where the tuner finds the model's errors (docs/tuning.md,
issue 17). So the session pipeline (:mod:`nmes.pipeline`) tunes each reference inside
:func:`tuning_box`: a box around the protocol's conservative gains and the patient's best gain
set that ran safely so far, :data:`nmes.tuning.TRUST_RADIUS` wide on each side, which moves
with the patient's runs from one session to the next. The clinic's workers pass the
patient's stored runs that a job names (:func:`stored_runs_box`), the in-silico study each
subject's past runs: the same region from the same evidence.
"""

from __future__ import annotations

from collections.abc import Sequence

from nmes.bayes.optimiser import RunObservation, SafetySettings
from nmes.bayes.platform import StoredRun, run_evidence
from nmes.paper import Gains
from nmes.protocols import CLOSED_LOOP_SEGMENTS
from nmes.tuning import GainBox, trust_region

TRUST_ANCHORS: tuple[Gains, ...] = tuple(g.as_tuple() for _, g in CLOSED_LOOP_SEGMENTS)
"""The conservative gains every trust region holds: those of the closed-loop identification
segments (:data:`nmes.protocols.CLOSED_LOOP_SEGMENTS`; the paper's first empirical set and a set
low in SPEC 5's box). In a first session nothing else has run on the patient."""


def trust_centres(evidence: Sequence[RunObservation] = (), *,
                  safety: SafetySettings | None = None) -> list[Gains]:
    """The centres of a reference's trust region: :data:`TRUST_ANCHORS` and the gains of the
    patient's best safe run of that reference (lowest RMSE), if any.

    ``evidence`` are the patient's controlled runs of one reference
    (:class:`nmes.bayes.RunObservation`, other patients' runs ignored); a run is safe by
    :meth:`~nmes.bayes.RunObservation.safe` (it tracked, without riding the PW bound). Only the
    best one moves the region: a run that merely did not fail (an aggressive empirical set that
    oscillated within the band) is no reason to search around it.
    """
    centres = list(TRUST_ANCHORS)
    best = best_safe_run(evidence, safety=safety)
    if best is not None:
        centres.append(best.gains)
    return centres


def best_safe_run(evidence: Sequence[RunObservation] = (), *,
                  safety: SafetySettings | None = None) -> RunObservation | None:
    """The patient's safe run of lowest RMSE among ``evidence`` (one reference's runs; other
    patients' ignored), or None: the trust region's moving centre and the incumbent the
    tuner must beat (:func:`nmes.tuning.keep_incumbent`)."""
    rules = safety or SafetySettings()
    safe = [o for o in evidence if not o.patient and o.safe(rules)]
    return min(safe, key=lambda o: o.rmse_deg) if safe else None


def stored_evidence(runs: Sequence[StoredRun], reference: str) -> list[RunObservation]:
    """The patient's own stored runs of ``reference`` that are evidence about their gains
    (:func:`nmes.bayes.platform.run_evidence`: complete runs, and runs stopped for a cause the
    gains explain), as the pipeline takes them (:class:`nmes.pipeline.SessionRequest`)."""
    own = (run_evidence(r) for r in runs if r.reference == reference and not r.patient)
    return [o for o in own if o is not None]


def tuning_box(evidence: Sequence[RunObservation] = ()) -> GainBox:
    """The tuner's box for one reference: :func:`nmes.tuning.trust_region` of
    :func:`trust_centres` (inside SPEC 5's box)."""
    return trust_region(trust_centres(evidence))


def stored_runs_box(runs: Sequence[StoredRun], reference: str) -> GainBox:
    """:func:`tuning_box` of the patient's own stored runs of ``reference`` that are evidence
    about their gains (:func:`nmes.bayes.platform.run_evidence`: complete runs, and runs
    stopped for a cause the gains explain); what the clinic's tuning job searches in."""
    return tuning_box(stored_evidence(runs, reference))
