"""The next-session preparation proposes the Bayesian optimiser's gains (docs/bayes.md, "In
the platform"): from the patient's stored controlled runs, with the clinic's other patients of
the same condition as the population, never another clinic's; real workers on both stacks."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select

from backend.errors import InvalidError
from backend.models import Job, Run, TherapySession, TuningRecord
from backend.services import evidence, jobs, modeling
from nmes.bayes import PROPOSAL_OVER_MODEL_P, in_trust_region, scale
from nmes.tuning import SPEC_BOX
from tests.integration import seeding
from tests.integration.stack import Stack

pytestmark = pytest.mark.slow


def _cancel_all_but(stack: Stack, keep: int) -> None:
    with stack.factory() as db:
        for job in db.scalars(select(Job).where(Job.id != keep, Job.state == "queued")):
            modeling.cancel_job(db, job=job)
        db.commit()


def _runs_of(db, patient_id: int) -> set[int]:
    return set(db.scalars(select(Run.id).where(Run.patient_id == patient_id)))


def test_next_session_job_proposes_from_the_patients_runs_and_the_clinics(stack: Stack) -> None:
    with stack.factory() as db:
        clinic = seeding.seed_clinic(db, "Clinic A")
        other_clinic = seeding.seed_clinic(db, "Clinic B")
        mate = seeding.patient_with_history(db, clinic, "H2", n_sessions=1, seed=4)
        stranger = seeding.patient_with_history(db, other_clinic, "X1", n_sessions=1, seed=6)
        history = seeding.patient_with_history(db, clinic, "H1", n_sessions=2)
        last = db.get(TherapySession, history.session_ids[-1])
        assert last is not None
        job = jobs.enqueue_next_session(db, session=last)  # queued by the close already
        db.commit()
        job_id, b, clinician_id = job.id, job.params["bayes"], clinic.clinician_id
        # own evidence: the tuned and empirical controlled runs (the imported one has no gains)
        assert b["own_run_ids"] == sorted(history.tuned + history.empirical)
        assert b["session_index"] == 2  # the third session
        assert set(b["population_run_ids"]) == set(mate.tuned + mate.empirical)
        assert not set(b["population_run_ids"]) & _runs_of(db, stranger.patient_id)
    _cancel_all_but(stack, job_id)
    stack.start_worker()
    done = stack.wait(job_id)
    assert done.state == "succeeded", (done.error, stack.logs())
    with stack.factory() as db:
        tunings = db.scalars(select(TuningRecord).where(TuningRecord.job_id == job_id)).all()
        assert sorted(t.reference for t in tunings) == ["sine", "step"]
        own_runs = {r.id: r for r in db.scalars(select(Run).where(
            Run.id.in_(history.tuned + history.empirical)))}
        for t in tunings:
            bay = t.settings["bayes"]
            mine = [r for r in own_runs.values() if r.reference == t.reference]
            assert bay["own_runs"] + bay["own_ignored"] == len(mine)
            assert bay["population_patients"] == 1 and bay["population_runs"] >= 1
            assert bay["status"] == "proposed", bay
            i = bay["proposal_index"]
            assert i == len(t.candidates) - 1
            cand = t.candidates[i]
            assert cand["source"] == modeling.PROPOSAL_SOURCE
            assert len(cand["response"]["angle_deg"]) == len(t.settings["t_s"])
            # rests on this patient's safe runs: the proposal is the page's default when the
            # GPs give it a clear chance to beat the model's best (index 0), else that one is
            p_better = bay["model_best"]["p_proposal_better"]
            assert bay["proposal"]["centred_on_own"] and 0 <= p_better <= 1
            assert bay["default_index"] == (i if p_better >= PROPOSAL_OVER_MODEL_P else 0)
            g = np.array([cand["gains"][k] for k in ("alpha1", "alpha2", "ks", "beta")])
            ran = np.array([[r.alpha1, r.alpha2, r.ks, r.beta] for r in mine])
            assert in_trust_region(scale(g, SPEC_BOX), scale(ran, SPEC_BOX),
                                   bay["proposal"]["settings"]["trust_radius"])[0]
            best = bay["model_best"]
            assert best["gains"] == t.candidates[0]["gains"]
            lo, hi = best["rmse_interval_deg"]
            assert lo <= best["expected_rmse_deg"] <= hi
            # runs_near counts the runs the proposal rests on (the ignored ones left out)
            # within the trust radius of the model's best gains
            radius = bay["proposal"]["settings"]["trust_radius"]
            g_best = np.array([best["gains"][k] for k in ("alpha1", "alpha2", "ks", "beta")])
            dist = np.max(np.abs(scale(ran, SPEC_BOX) - scale(g_best, SPEC_BOX)), axis=1)
            near = int(np.sum(dist <= radius + 1e-12))
            assert near - bay["own_ignored"] <= best["runs_near"] <= near, (best, near)
            # the clinician can choose it like any candidate
            chosen = modeling.choose_gains(db, tuning=t, user_id=clinician_id, candidate_index=i)
            assert chosen.chosen_gains == cand["gains"]
        db.rollback()


def test_the_population_never_crosses_clinics(embedded: Stack) -> None:
    with embedded.factory() as db:
        clinic = seeding.seed_clinic(db, "Clinic A")
        other_clinic = seeding.seed_clinic(db, "Clinic B")
        stranger = seeding.patient_with_history(db, other_clinic, "X1", n_sessions=1, seed=6)
        patient = seeding.new_patient(db, clinic, "H1")
        db.flush()
        assert evidence.population_run_ids(db, patient=patient) == []
        theirs = sorted(stranger.tuned + stranger.empirical)
        # a job naming another clinic's runs as the population is refused when it loads them
        with pytest.raises(InvalidError, match="same clinic"):
            evidence.load_evidence(db, patient_id=patient.id, own_ids=[],
                                   population_ids=theirs)
        # nor can another patient's runs pass as the patient's own
        with pytest.raises(InvalidError, match="not evidence runs of patient"):
            evidence.load_evidence(db, patient_id=patient.id, own_ids=theirs[:1],
                                   population_ids=[])
        own, pop = evidence.load_evidence(db, patient_id=stranger.patient_id, own_ids=theirs,
                                          population_ids=[])
        assert [r.run_id for r in own] == [str(i) for i in theirs] and pop == []
        assert all(r.patient == "" and r.complete for r in own)
