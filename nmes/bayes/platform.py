"""The optimiser in the clinic: stored controlled runs as evidence, one session's proposal.

The platform's next-session preparation (``workers.steps``) loads the patient's stored
controlled runs, and those of the clinic's other patients of the same condition, as plain
:class:`StoredRun` objects and calls :func:`session_proposal` after the IGA ranked its
candidates on the session's freshly trained ensemble. Nothing here touches SQL, HTTP or Celery.

Which stored runs are evidence (:func:`run_evidence`, docs/bayes.md "In the platform"):

- a **complete** run (reached its plan) counts as recorded;
- a run stopped early for a cause that says something about the gains
  (:data:`GAIN_STOP_CAUSES`: tracking lost, the knee out of its safe range, the patient's
  button) counts, with the rest of the planned run counted as out of the tracking band (so it
  is never "safe" unless it tracked most of the plan);
- a run stopped early for any other cause (the clinician's stop, the link, the bridge, the
  sensor) is not evidence about the gains and is left out (counted in ``own_ignored``).

Which gains the page preselects (:func:`default_choice`): the proposal, when its trust region
is centred on this patient's own safe runs (it was then checked against the patient's runs:
within the trust radius of a gain set that ran safely, P(NC) and P(at the bound) each <= 5 %)
and the same GPs give it at least :data:`~nmes.bayes.optimiser.PROPOSAL_OVER_MODEL_P` chance
of a lower RMSE than the model's best; otherwise (a cold start from the population, or no
clear evidence for the proposal) the model's best, the paper's choice. The clinician may pick
either.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from nmes.bayes.optimiser import (
    PROPOSAL_OVER_MODEL_P,
    Assessment,
    Proposal,
    RunObservation,
    SafetySettings,
    proposal_preferred,
    propose,
)
from nmes.bayes.prior import model_prior, observation
from nmes.narx import NarxMlp
from nmes.recordings import Recording
from nmes.simulation import simulate_closed_loop
from nmes.tuning import DEFAULT_BOX, GainBox, as_models

GAIN_STOP_CAUSES = frozenset({"tracking_lost", "angle_out_of_range", "patient_button"})
"""Early stops that are evidence about the gains (the bridge's ``stop_cause`` values)."""

EVIDENCE_ROLES = ("tuned", "empirical")
"""Roles of the controlled runs that are evidence (never the identification run)."""

PROPOSAL, MODEL_BEST = "proposal", "model_best"


@dataclass(frozen=True)
class StoredRun:
    """One stored controlled run, as the optimiser needs it.

    Attributes
    ----------
    recording : the samples (``t_s``, ``ref_deg``, ``angle_deg``, ``pw_us``).
    reference : "sine" or "step".
    gains : (alpha1, alpha2, ks, beta) the run used.
    session_index : 0-based index of the patient's session the run belongs to.
    pw_upper_us : the run's PW upper bound (us).
    planned_s : the planned duration (s).
    complete : whether it reached its plan (the platform's ``Run.complete``).
    stop_cause : why it stopped, if it did (None for a completed run).
    role : "tuned" or "empirical".
    patient : "" for this patient; an identifier for another patient of the clinic.
    run_id : the platform's id, for the record.
    """

    recording: Recording
    reference: str
    gains: tuple[float, float, float, float]
    session_index: int
    pw_upper_us: float
    planned_s: float
    complete: bool
    stop_cause: str | None
    role: str
    patient: str = ""
    run_id: str = ""


def run_evidence(run: StoredRun) -> RunObservation | None:
    """The run as evidence (module notes), or None when its end says nothing about the gains."""
    if not run.complete and run.stop_cause not in GAIN_STOP_CAUSES:
        return None
    obs = observation(run.recording, run.gains, session_index=run.session_index,
                      pw_upper_us=run.pw_upper_us, patient=run.patient, gain_set=run.role)
    if run.complete or run.planned_s <= 0:
        return obs
    t = run.recording.t_s
    share = min(1.0, float(t[-1] - t[0]) / run.planned_s) if len(t) > 1 else 0.0
    return RunObservation(obs.gains, obs.session_index, obs.rmse_deg,
                          obs.in_band_fraction * share, obs.pw_saturation_fraction,
                          obs.patient, obs.gain_set)


@dataclass(frozen=True)
class SessionProposal:
    """One reference's proposal for a session, with the model's best judged by the same GPs.

    ``status`` is "proposed" or "no_safe_run" (neither this patient nor the population has a
    safe run of the reference: no proposal, the model's best stands). ``default`` is
    :data:`PROPOSAL` or :data:`MODEL_BEST` (:func:`default_choice`), ``default_reason`` why.
    ``response_angle_deg`` / ``response_pw_us`` are the proposal simulated on the first
    model (the fast path, controller rate) at ``response_t_s``.
    """

    reference: str
    status: str
    session_index: int
    proposal: Proposal | None
    model_best: Assessment | None
    default: str
    default_reason: str
    own_runs: int
    own_ignored: int
    population_runs: int
    population_patients: int
    elapsed_s: float
    response_t_s: npt.NDArray[np.float64] | None = None
    response_angle_deg: npt.NDArray[np.float64] | None = None
    response_pw_us: npt.NDArray[np.float64] | None = None

    @property
    def default_is_proposal(self) -> bool:
        """Whether the page preselects the proposal (else the model's best)."""
        return self.default == PROPOSAL

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (without the response arrays)."""
        return {"reference": self.reference, "status": self.status,
                "session_index": self.session_index,
                "proposal": self.proposal.to_dict() if self.proposal else None,
                "model_best": self.model_best.to_dict() if self.model_best else None,
                "default": self.default, "default_reason": self.default_reason,
                "own_runs": self.own_runs, "own_ignored": self.own_ignored,
                "population_runs": self.population_runs,
                "population_patients": self.population_patients, "elapsed_s": self.elapsed_s}


def default_choice(proposal: Proposal | None) -> tuple[str, str]:
    """The gain set the page preselects and why (module notes; docs/bayes.md): the proposal
    when it rests on this patient's safe runs and the GPs prefer it to the model's best
    (:func:`nmes.bayes.proposal_preferred`, the study's rule too), else the model's best."""
    if proposal is None:
        return MODEL_BEST, "no proposal: no safe run of this reference to start from"
    if not proposal.centred_on_own:
        return MODEL_BEST, ("cold start: the proposal rests on the clinic's other patients "
                            "only, not on a safe run of this patient")
    region = ("the proposal lies within the trust region of this patient's safe runs and "
              "passed the safety thresholds on them")
    p_better = proposal.assessments[0].p_proposal_better if proposal.assessments else None
    if p_better is None:
        return PROPOSAL, region
    chance = (f"a {p_better:.0%} chance of a lower RMSE than the model's best "
              f"({PROPOSAL_OVER_MODEL_P:.0%} needed)")
    if not proposal_preferred(proposal):
        return MODEL_BEST, f"the patient's runs give the proposal only {chance}"
    return PROPOSAL, f"{region}, with {chance}"


def session_proposal(
    model: NarxMlp | Sequence[NarxMlp], *, reference: str, condition: str, pw0_us: float,
    pw_upper_us: float, session_index: int, own: Sequence[StoredRun],
    population: Sequence[StoredRun] = (), model_candidates: npt.ArrayLike | None = None,
    box: GainBox = DEFAULT_BOX, duration_s: float | None = None, seed: int = 0,
    safety: SafetySettings | None = None, n_candidates: int = 384,
) -> SessionProposal:
    """The Bayesian optimiser's gains of one reference for a session (module notes).

    Parameters
    ----------
    model : the session's model or ensemble (the prior; an ensemble's spread its uncertainty).
    reference, condition : what is tuned, for whom.
    pw0_us, pw_upper_us : the session's PW0 (rho_min) and upper bound (us).
    session_index : 0-based index of the session the proposal is for.
    own : this patient's stored controlled runs (any reference: filtered here).
    population : the clinic's other patients of the same condition (``patient`` set); the
        caller selects them within one clinic only.
    model_candidates : (k, 4) the IGA's ranked gain sets on ``model``, best first: among the
        candidates, and the first is assessed as the model's best.
    box : the tuning box; duration_s : run length (default the condition's); seed : draws.
    safety : thresholds (:class:`~nmes.bayes.optimiser.SafetySettings`).
    n_candidates : random candidates of the optimiser's first pass.
    """
    started = time.perf_counter()
    mine = [r for r in own if r.reference == reference]
    own_obs = [o for o in (run_evidence(r) for r in mine) if o is not None]
    pop_obs = [o for o in (run_evidence(r) for r in population
                           if r.reference == reference and r.patient) if o is not None]
    cands = (None if model_candidates is None
             else np.asarray(model_candidates, float).reshape(-1, 4))
    prior = model_prior(model, reference, condition, pw0_us=pw0_us, pw_upper_us=pw_upper_us,
                        duration_s=duration_s)
    counts: dict[str, Any] = {
        "own_runs": len(own_obs), "own_ignored": len(mine) - len(own_obs),
        "population_runs": len(pop_obs), "population_patients": len({o.patient for o in pop_obs})}
    try:
        proposal = propose(own_obs, prior, session_index=session_index, box=box,
                           population=pop_obs, safety=safety, model_candidates=cands,
                           n_candidates=n_candidates, seed=seed,
                           assess=None if cands is None or not len(cands) else cands[:1])
    except ValueError:
        default, why = default_choice(None)
        return SessionProposal(reference, "no_safe_run", session_index, None, None, default,
                               why, elapsed_s=time.perf_counter() - started, **counts)
    first = as_models(model)[0]
    # the fast path (float32 kernel): the float64 reference path takes about 1 s of CPU for
    # one 60 s run, for a response that is only drawn
    sim = simulate_closed_loop(first, np.array(proposal.gains.as_tuple()), reference,
                               condition, pw0_us=pw0_us, pw_upper_us=pw_upper_us,
                               duration_s=duration_s, fast=True)
    default, why = default_choice(proposal)
    return SessionProposal(
        reference, "proposed", session_index, proposal,
        proposal.assessments[0] if proposal.assessments else None, default, why,
        elapsed_s=time.perf_counter() - started, response_t_s=sim.t_s,
        response_angle_deg=sim.angle_deg[0], response_pw_us=sim.pw_us[0], **counts)
