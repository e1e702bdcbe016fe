"""Real worker processes on both stacks: the later-session and first-session paths, a worker
killed during training, a cancelled tuning, duplicated tasks."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from sqlalchemy import select

from backend import job_queue
from backend.models import Job, ModelVersion, Patient, TherapySession, TuningRecord
from backend.services import evidence, flows, jobs, modeling, sessions
from nmes.plant import VirtualKnee
from nmes.trust import best_safe_run, stored_evidence, stored_runs_box, tuning_box
from tests.integration import seeding
from tests.integration.stack import Stack, count, make_stack
from workers import steps
from workers.config import WorkerSettings

pytestmark = pytest.mark.slow


def _cancel_other_jobs(stack: Stack, patient_id: int, keep: int) -> list[int]:
    """Cancel the queued jobs the seeding queued (earlier sessions): only ``keep`` runs."""
    with stack.factory() as db:
        jobs = db.scalars(select(Job).where(Job.patient_id == patient_id, Job.id != keep,
                                            Job.state == "queued")).all()
        for job in jobs:
            modeling.cancel_job(db, job=job)
        db.commit()
        return [j.id for j in jobs]


def test_next_session_is_prepared_from_exactly_the_right_recordings(stack: Stack) -> None:
    with stack.factory() as db:
        clinic = seeding.seed_clinic(db)
        history = seeding.patient_with_history(db, clinic, "H1", n_sessions=3)
        last = db.get(TherapySession, history.session_ids[-1])
        assert last is not None and last.state == "closed"
        # closing the session queued this job already; queueing it again returns the same one
        job = jobs.enqueue_next_session(db, session=last)
        db.commit()
        job_id = job.id
    others = _cancel_other_jobs(stack, history.patient_id, job_id)
    stack.start_worker()
    seen: list[tuple[str, str]] = []
    done = stack.wait(job_id, seen=seen)
    assert done.state == "succeeded", (done.error, stack.logs())
    assert done.attempts == 1
    with stack.factory() as db:
        models = db.scalars(select(ModelVersion).where(
            ModelVersion.patient_id == history.patient_id)).all()
        assert [m.job_id for m in models] == [job_id]
        lineage = modeling.model_lineage(db, model_id=models[0].id)
        # the identification run, every tuned run of the 3 sessions and the imported tuned one;
        # none of the empirical runs
        assert lineage == history.training_runs
        assert not set(lineage) & set(history.empirical)
        assert len(history.tuned) == 6 and len(history.imported_tuned) == 1
        tunings = db.scalars(select(TuningRecord).where(TuningRecord.job_id == job_id)).all()
        assert sorted(t.reference for t in tunings) == ["sine", "step"]
        for t in tunings:
            assert t.model_version_id == models[0].id and t.session_id is None
            assert t.settings["prepared_after_session_id"] == history.session_ids[-1]
            iga = [c for c in t.candidates if c.get("source") != modeling.PROPOSAL_SOURCE]
            assert t.settings["preset"] == "later-session" and len(iga) == 30
            costs = [c["cost"] for c in iga]
            # the patient's best safe run is first unless the models predicted a clear gain
            assert costs[1:] == sorted(costs[1:])
        # each reference was tuned in the trust region its own safe runs moved (nmes.trust)
        own, _ = evidence.load_evidence(
            db, patient_id=history.patient_id, population_ids=[],
            own_ids=evidence.own_run_ids(db, patient_id=history.patient_id))
        boxes = {t.reference: t.settings["box"] for t in tunings}
        assert boxes == {ref: stored_runs_box(own, ref).to_dict() for ref in boxes}
        for t in tunings:  # ... and their best safe run is the incumbent the tuner had to beat
            best = best_safe_run(stored_evidence(own, t.reference))
            if best is None:
                assert "incumbent" not in t.settings
                continue
            assert tuple(t.settings["incumbent"]["gains"].values()) == best.gains
            assert t.settings["incumbent"]["recorded_rmse_deg"] == best.rmse_deg
        assert any("incumbent" in t.settings for t in tunings)
        assert any(b != tuning_box().to_dict() for b in boxes.values())
        # the next session gets them when it reaches tuning
        patient = db.get(Patient, history.patient_id)
        assert patient is not None
        knee = VirtualKnee.from_preset("healthy", 3)
        nxt = seeding._session_start(db, clinic, patient, knee)
        assert nxt.state == "tuning"
        flows.rho_recorded(db, session=nxt)
        attached = modeling.list_tuning_results(db, session_id=nxt.id)
        assert sorted(t.id for t in attached) == sorted(t.id for t in tunings)
        # ... tuned for the closed session's rho: today's differ, so they are tuned again
        today = (nxt.rho_min_us, nxt.pw_upper_us)
        assert all((t.settings["pw0_us"], t.settings["pw_upper_us"]) != today for t in tunings)
        assert {t.reference for t in modeling.stale_references(db, session=nxt)} == \
            {"sine", "step"}
        retune = db.scalars(select(Job).where(Job.session_id == nxt.id,
                                              Job.kind == "tune_gains")).one()
        assert retune.params["target"] == "current"
        assert (retune.params["pw0_us"], retune.params["pw_upper_us"]) == today
        assert retune.params["model_version_id"] == models[0].id
        assert retune.params["preset"] == "later-session"
        nxt_id, retune_id = nxt.id, retune.id
        db.commit()
        # the cancelled jobs never produced anything
        assert count(stack.factory, select(TuningRecord.id).where(
            TuningRecord.job_id.in_(others))) == 0
    again = stack.wait(retune_id)
    assert again.state == "succeeded", (again.error, stack.logs())
    with stack.factory() as db:
        nxt = db.get(TherapySession, nxt_id)
        assert nxt is not None and modeling.stale_references(db, session=nxt) == []
        fresh = db.scalars(select(TuningRecord).where(TuningRecord.job_id == retune_id)).all()
        assert sorted(t.reference for t in fresh) == ["sine", "step"]
        assert all(t.session_id == nxt_id and (t.settings["pw0_us"], t.settings["pw_upper_us"])
                   == (nxt.rho_min_us, nxt.pw_upper_us) for t in fresh)
    assert ("running", "training") in seen and seen[-1] == ("succeeded", "done")
    assert done.progress["history"]["training"] and done.progress["history"]["step"]


def test_first_session_path_starts_when_the_identification_run_is_stored(stack: Stack) -> None:
    with stack.factory() as db:
        clinic = seeding.seed_clinic(db)
        patient = seeding.new_patient(db, clinic, "P1")
        knee = VirtualKnee.from_preset("healthy", 5)
        history = seeding.History(patient_id=patient.id)
        session = seeding._session_start(db, clinic, patient, knee)
        assert session.state == "identification"
        run = seeding.identification(db, clinic, session, knee, history)
        db.commit()
        jobs = db.scalars(select(Job).where(Job.patient_id == patient.id)).all()
        assert [(j.kind, j.session_id, j.params["target"]) for j in jobs] == [
            ("prepare_next_session", session.id, "current")], "no job queued by itself"
        assert jobs[0].params["run_ids"] == [run.id]
        job_id, session_id = jobs[0].id, session.id
        sessions.complete_identification(db, session=session)
        db.commit()
    stack.start_worker()
    done = stack.wait(job_id)
    assert done.state == "succeeded", (done.error, stack.logs())
    with stack.factory() as db:
        tunings = modeling.list_tuning_results(db, session_id=session_id)
        assert sorted(t.reference for t in tunings) == ["sine", "step"]
        assert all(t.settings["preset"] == "first-session" for t in tunings)
        for t in tunings:  # Ng = 6 (SPEC 5), the recommendation's fallback (and probe pick)
            sources = [c.get("source", "") for c in t.candidates]
            assert sources.count("") == 6 and sources.count("fallback") == 1
            rec = t.settings["settings"]["recommendation"]
            assert rec["kind"] in ("model", "fallback") and 0 <= rec["index"] < len(sources)
        mv = modeling.get_model_version(db, model_id=done.result["model_version_id"])
        assert modeling.model_lineage(db, model_id=mv.id) == [run.id]
        # the clinician can pick from them at the tuning step
        chosen = modeling.choose_gains(db, tuning=tunings[0], user_id=clinic.clinician_id,
                                       candidate_index=0)
        assert chosen.chosen_gains == tunings[0].candidates[0]["gains"]


def _patient_with_one_session(stack: Stack) -> tuple[int, int]:
    with stack.factory() as db:
        clinic = seeding.seed_clinic(db)
        patient = seeding.new_patient(db, clinic, "K1")
        knee = VirtualKnee.from_preset("healthy", 7)
        history = seeding.History(patient_id=patient.id)
        seeding.past_session(db, clinic, patient, knee, history, close=False)
        _cancel_all(db, patient.id)
        db.commit()
        return patient.id, history.session_ids[0]


def _cancel_all(db: object, patient_id: int) -> None:
    from sqlalchemy.orm import Session

    assert isinstance(db, Session)
    for job in db.scalars(select(Job).where(Job.patient_id == patient_id,
                                            Job.state == "queued")):
        modeling.cancel_job(db, job=job)


def test_worker_killed_during_training_the_job_completes_once(stack: Stack) -> None:
    patient_id, _ = _patient_with_one_session(stack)
    # big enough that the training lasts well beyond a few progress reports (a small network
    # can finish between two polls on a fast or a loaded machine)
    slow = {**seeding_config(), "hidden_units": 250, "max_epochs": 60}
    with stack.factory() as db:
        patient = db.get(Patient, patient_id)
        assert patient is not None
        job = jobs.enqueue(db, kind="train_model", patient=patient, requested_by_id=None,
                                  params={"config": slow})
        db.commit()
        job_id = job.id
    first = stack.start_worker("a")
    seen: list[tuple[str, str]] = []
    stack.wait(job_id, seen=seen, until=lambda j: (j.progress.get("epoch") or 0) >= 2)
    stack.kill(first)
    assert stack.job(job_id).state == "running"  # the row still says so: nobody updated it
    stack.start_worker("b")
    done = stack.wait(job_id, seen=seen)
    assert done.state == "succeeded", (done.error, stack.logs())
    assert done.attempts == 2
    assert count(stack.factory, select(ModelVersion.id).where(
        ModelVersion.patient_id == patient_id)) == 1
    states = [s for s, _ in seen]
    assert states[0] == "queued" and states[-1] == "succeeded"
    # running under worker a, put back by the sweep once its heartbeat stopped, then b (the
    # queued state between the two may be shorter than a poll)
    assert any(phase == "queued again" for _, phase in seen)
    assert states.index("running") < states.index("succeeded")
    assert done.progress["attempt"] == 2


@pytest.fixture(params=[pytest.param("embedded", id="embedded"),
                        pytest.param("pg_redis", id="pg_redis", marks=pytest.mark.postgres),
                        pytest.param("pg_rabbitmq", id="pg_rabbitmq",
                                     marks=pytest.mark.postgres)])
def default_lease_stack(request: pytest.FixtureRequest, tmp_path: Path,
                        worker_id: str) -> Iterator[Stack]:
    """Each stack with the workers' default lease and sweep (the other tests shorten them)."""
    fields = WorkerSettings.model_fields
    yield from make_stack(request.param, tmp_path, worker_id, extra_env={
        "NMES_JOB_LEASE_S": str(fields["job_lease_s"].default),
        "NMES_SWEEP_INTERVAL_S": str(fields["sweep_interval_s"].default)})


def _wait_ready(stack: Stack, name: str, timeout_s: float = 120.0) -> None:
    log = stack.tmp / f"worker-{name}.log"
    deadline = time.monotonic() + timeout_s
    while not (log.exists() and " ready." in log.read_text(errors="replace")):
        assert time.monotonic() < deadline, f"worker {name} not ready\n{stack.logs()}"
        time.sleep(0.2)


def test_a_killed_workers_job_is_taken_over_by_a_running_worker(
        default_lease_stack: Stack, record_property: Callable[[str, object], None]) -> None:
    stack = default_lease_stack
    patient_id, _ = _patient_with_one_session(stack)
    # trains long enough to be killed mid-job (two workers, both ready, before it is queued)
    slow = {**seeding_config(), "hidden_units": 250, "max_epochs": 200}
    workers = {name: stack.start_worker(name) for name in ("a", "b")}
    for name in workers:
        _wait_ready(stack, name)
    with stack.factory() as db:
        patient = db.get(Patient, patient_id)
        assert patient is not None
        job_id = jobs.enqueue(db, kind="train_model", patient=patient, requested_by_id=None,
                              params={"config": slow}).id
        db.commit()
    running = stack.wait(job_id, until=lambda j: (j.progress.get("epoch") or 0) >= 2)
    # the token is host:pid:random; the other worker is idle
    first = next(p for p in workers.values() if f":{p.pid}:" in str(running.worker))
    killed_at = time.monotonic()
    stack.kill(first)
    taken = stack.wait(job_id, timeout_s=180, until=lambda j: j.state == "running"
                       and j.worker not in (None, running.worker))
    takeover_s = time.monotonic() - killed_at
    done = stack.wait(job_id)
    record_property("takeover_s", round(takeover_s, 1))
    print(f"\n{stack.name}: job {job_id} taken over {takeover_s:.1f} s after SIGKILL")
    assert done.state == "succeeded", (done.error, stack.logs())
    assert taken.attempts == done.attempts == 2 and done.worker == taken.worker
    assert count(stack.factory, select(ModelVersion.id).where(
        ModelVersion.patient_id == patient_id)) == 1


def seeding_config() -> dict[str, object]:
    """The fast identification configuration of the tests."""
    from tests.integration.stack import FAST_CONFIG

    return dict(FAST_CONFIG)


def test_cancelled_tuning_stops_and_stores_nothing(stack: Stack) -> None:
    patient_id, session_id = _patient_with_one_session(stack)
    with stack.factory() as db:
        spec = steps.JobSpec(None, "train_model", patient_id, None, {
            "run_ids": jobs.training_run_ids(db, patient_id=patient_id),
            "config": seeding_config(), "seed": 0})
        mv = modeling.get_model_version(db, model_id=steps.run_job(
            steps.InlineRunner(db), spec)["model_version_id"])
        patient = db.get(Patient, patient_id)
        assert patient is not None
        # far more generations than the test will wait for
        job = jobs.enqueue(db, kind="tune_gains", patient=patient, requested_by_id=None,
                                  session_id=session_id, params={
                                      "references": ["sine"], "model_version_id": mv.id,
                                      "iga": {"population": 10, "mutation_rate": 0.3,
                                              "generations": 5000}})
        db.commit()
        job_id = job.id
    stack.start_worker()
    stack.wait(job_id, until=lambda j: (j.progress.get("generation") or 0) >= 3)
    with stack.factory() as db:
        modeling.cancel_job(db, job=modeling.get_job(db, job_id=job_id))
        db.commit()
    done = stack.wait(job_id, timeout_s=30)
    assert done.state == "cancelled", (done.error, stack.logs())
    assert done.progress["generation"] < done.progress["generations"] / 10
    assert count(stack.factory, select(TuningRecord.id).where(
        TuningRecord.job_id == job_id)) == 0
    # the worker is free again: a new job runs
    with stack.factory() as db:
        patient = db.get(Patient, patient_id)
        assert patient is not None
        nxt = jobs.enqueue(db, kind="tune_gains", patient=patient, requested_by_id=None,
                                  session_id=session_id,
                                  params={"references": ["step"], "model_version_id": mv.id})
        db.commit()
        nxt_id = nxt.id
    assert stack.wait(nxt_id).state == "succeeded"




def test_duplicated_tasks_produce_one_model_version(embedded: Stack) -> None:
    patient_id, _ = _patient_with_one_session(embedded)
    with embedded.factory() as db:
        patient = db.get(Patient, patient_id)
        assert patient is not None
        job = jobs.enqueue(db, kind="train_model", patient=patient,
                                  requested_by_id=None)
        db.commit()
        job_id = job.id
    for _ in range(3):  # a broker redelivery, a sweep, a user's double click ...
        assert job_queue.resend(job_id)
    embedded.start_worker("a")
    embedded.start_worker("b")
    done = embedded.wait(job_id)
    assert done.state == "succeeded", (done.error, embedded.logs())
    assert done.attempts == 1
    assert count(embedded.factory, select(ModelVersion.id).where(
        ModelVersion.patient_id == patient_id)) == 1
