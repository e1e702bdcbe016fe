"""The optimiser in the clinic (nmes.bayes.platform): which stored runs are evidence, the
proposal with the model's best judged by the same GPs, and which one the page preselects."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nmes.bayes import (
    PROPOSAL_OVER_MODEL_P,
    Assessment,
    Proposal,
    SafetySettings,
    proposal_preferred,
    propose,
    unscale,
)
from nmes.bayes.platform import (
    MODEL_BEST,
    PROPOSAL,
    StoredRun,
    default_choice,
    run_evidence,
    session_proposal,
)
from nmes.control import RiseController, RiseGains
from nmes.plant import VirtualKnee
from nmes.protocols import ControlledRun, execute
from nmes.recordings import Recording
from nmes.tuning import DEFAULT_BOX
from tests.unit.test_bayes import START, Patient, biased_prior
from tests.unit.test_simulation import first_order_model

GAINS = (2.0, 3.0, 20.0, 3.0)


def _recording(n: int, in_band_until: int, pw_upper: float = 250.0) -> Recording:
    t = np.arange(n) * 0.005
    ref = np.full(n, 20.0)
    angle = np.where(np.arange(n) < in_band_until, 20.0, 0.0)
    return Recording(t, ref, angle, np.full(n, 150.0))


def _stored(rec: Recording, *, complete: bool, cause: str | None, planned_s: float = 10.0,
            reference: str = "sine", patient: str = "") -> StoredRun:
    return StoredRun(rec, reference, GAINS, 1, 250.0, planned_s, complete, cause, "tuned",
                     patient)


def test_a_complete_run_counts_as_recorded():
    o = run_evidence(_stored(_recording(2000, 2000), complete=True, cause=None))
    assert o is not None and o.in_band_fraction == pytest.approx(1.0)
    assert o.pw_saturation_fraction == 0.0 and o.session_index == 1


def test_a_run_stopped_for_a_cause_of_the_gains_counts_the_rest_as_out_of_band():
    # 2 s recorded, all in band, of a 10 s plan, ended by tracking loss: 20 % in band
    o = run_evidence(_stored(_recording(400, 400), complete=False, cause="tracking_lost"))
    assert o is not None and o.in_band_fraction == pytest.approx(0.2, abs=0.01)
    assert not o.safe(SafetySettings(in_band_min=0.5))


@pytest.mark.parametrize("cause", ["browser_stop", "link_lost", "bridge_error", "angle_frozen",
                                   "electrode_error", "stimulator_lost", "stop_unconfirmed"])
def test_a_run_stopped_early_for_another_cause_is_not_evidence(cause):
    assert run_evidence(_stored(_recording(400, 400), complete=False, cause=cause)) is None


def _proposal(centred_on_own: bool) -> Proposal:
    patient = Patient()
    own = [] if not centred_on_own else [patient.run(unscale(z, DEFAULT_BOX)[0], 0)
                                         for z in START]
    pop = [] if centred_on_own else [patient.run(unscale(z, DEFAULT_BOX)[0], 0, patient="P9")
                                     for z in START]
    return propose(own, biased_prior(), session_index=1, population=pop)


def test_the_default_is_the_proposal_only_when_it_rests_on_a_safe_run_of_this_patient():
    assert default_choice(_proposal(True))[0] == PROPOSAL
    cold = _proposal(False)
    assert not cold.centred_on_own and default_choice(cold)[0] == MODEL_BEST
    assert default_choice(None)[0] == MODEL_BEST


def test_the_model_best_is_assessed_by_the_same_gps_with_what_it_rests_on():
    patient = Patient()
    obs = [patient.run(unscale(z, DEFAULT_BOX)[0], 0) for z in START]
    far = unscale(np.array([0.95, 0.95, 0.05, 0.95]), DEFAULT_BOX)  # far from both runs
    near = np.array(obs[0].gains)
    p = propose(obs, biased_prior(), session_index=1, assess=np.vstack((far, near)))
    a_far, a_near = p.assessments
    assert not a_far.in_trust_region and not a_far.safe and a_far.runs_near == 0
    assert a_near.in_trust_region and a_near.runs_near >= 1
    lo, hi = a_far.rmse_interval_deg
    assert lo < a_far.expected_rmse_deg < hi
    # far from the runs the GP knows less: a wider interval (in log) than at a run
    assert np.log(hi / lo) > np.log(a_near.rmse_interval_deg[1] / a_near.rmse_interval_deg[0])
    assert p.runs_near >= 1 and p.to_dict()["assessments"][0]["runs_near"] == 0


@pytest.mark.slow
def test_session_proposal_on_a_model_from_stored_runs_of_a_virtual_knee():
    knee = VirtualKnee.from_preset("healthy", 3)
    runs = []
    for i, gains in enumerate([(3.0, 4.0, 25.0, 3.0), (4.0, 6.0, 30.0, 4.0)]):
        ctl = RiseController(*gains, pw0_us=150.0, pw_upper_us=300.0)
        rec = execute(ControlledRun(ctl, "sine", "healthy", duration_s=10.0), knee)
        runs.append(StoredRun(rec, "sine", gains, 0, 300.0, 10.0, True, None,
                              "tuned" if i == 0 else "empirical"))
    other = [StoredRun(runs[0].recording, "sine", runs[0].gains, 0, 300.0, 10.0, True, None,
                       "tuned", patient="p7")]
    step_only = [StoredRun(runs[0].recording, "step", runs[0].gains, 0, 300.0, 10.0, True,
                           None, "tuned")]
    sp = session_proposal(first_order_model(), reference="sine", condition="healthy",
                          pw0_us=150.0, pw_upper_us=300.0, session_index=1,
                          own=runs + step_only, population=other, duration_s=10.0,
                          model_candidates=np.array([[5.0, 5.0, 30.0, 5.0]]),
                          n_candidates=64)
    d = sp.to_dict()
    assert d["own_runs"] == 2 and d["population_runs"] == 1 and d["population_patients"] == 1
    if sp.status == "proposed":
        assert sp.proposal is not None and sp.model_best is not None
        assert sp.response_angle_deg is not None and sp.response_t_s is not None
        assert sp.response_angle_deg.shape == sp.response_t_s.shape
        assert d["default"] in (PROPOSAL, MODEL_BEST)
    else:
        assert sp.proposal is None and d["default"] == MODEL_BEST


def test_a_gain_set_judged_against_itself_has_even_odds_and_a_worse_one_favours_the_proposal():
    patient = Patient()
    obs = [patient.run(unscale(z, DEFAULT_BOX)[0], 0) for z in START]
    first = propose(obs, biased_prior(), session_index=1, seed=3)
    worst_run = max(obs, key=lambda o: o.rmse_deg).gains
    again = propose(obs, biased_prior(), session_index=1, seed=3,
                    assess=np.vstack((first.gains.as_tuple(), worst_run)))
    assert again.gains == first.gains  # assessing draws nothing: the same proposal
    itself, worse = again.assessments
    assert itself.p_proposal_better == pytest.approx(0.5)
    assert worse.p_proposal_better is not None and worse.p_proposal_better > 0.5
    assert again.to_dict()["assessments"][1]["p_proposal_better"] == worse.p_proposal_better


def _judged(p_better: float, *, best_safe: bool = True) -> Proposal:
    best = Assessment(RiseGains(2.0, 3.0, 25.0, 4.0), 4.7, (1.9, 11.8), 4.5, 0.01, 0.0,
                      best_safe, best_safe, 2, p_better)
    return Proposal(RiseGains(2.5, 3.5, 28.0, 4.2), "acquisition", 3.4, (2.1, 5.6), 4.0, 0.01, 0.02,
                    0.05, 6, 0, 500, 420, 0.3, {}, runs_near=3, centred_on_own=True,
                    assessments=(best,))


def test_the_page_and_the_study_run_the_proposal_only_when_the_gps_clearly_prefer_it():
    assert proposal_preferred(_judged(0.9))
    assert default_choice(_judged(0.9))[0] == PROPOSAL
    default, why = default_choice(_judged(0.6))
    assert default == MODEL_BEST and "60%" in why and f"{PROPOSAL_OVER_MODEL_P:.0%}" in why
    # the model's best judged unsafe on the patient's runs is not a reason on its own
    assert default_choice(_judged(0.6, best_safe=False))[0] == MODEL_BEST
    # nothing to compare with: the proposal stands
    assert proposal_preferred(replace(_judged(0.6), assessments=()))
