"""Cross-domain reactions, called by the entry points (routers, demo seed) after a state change.

The domain services change one thing each (a run, a session) and know nothing of jobs; what
one change sets off in another domain lives here, in one place:

- a run finalised (:func:`run_finalized`): a stored identification run queues the first
  session's preparation (train, then tune both references for this session);
- rho recorded (:func:`rho_recorded`): a later session reaching tuning takes the gains that
  were prepared for it when the previous session closed, and when today's rho tests moved PW0
  or the PW bound from what those gains were tuned for, they are tuned again at today's values
  on the same model (:func:`retune_for_today`; the study tunes after the day's rho tests too);
- tuning stored (:func:`tuning_stored`): prepared gains that reach a session already past its
  rho tests are checked the same way;
- a session closed (:func:`session_closed`): the next session's preparation is queued
  (retrain on all past data, tune both references with the later-session settings).

Each reaction is idempotent (queueing is deduplicated by the job's identity, attaching takes
only unattached results), so an entry point may call it after every change of its object.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from backend.models import Job, Run, TherapySession, TuningRecord
from backend.services import jobs, modeling
from backend.states import RUN_FINISHED, SessionState


def run_finalized(db: Session, *, run: Run) -> Job | None:
    """After a run changed: a finished identification run with samples, of a session still at
    the identification step, queues that session's preparation (other runs start nothing)."""
    if (run.role != "identification" or run.kind != "identification" or run.session_id is None
            or run.status not in RUN_FINISHED or run.n_samples <= 0):
        return None
    session = db.get(TherapySession, run.session_id)
    if session is None or session.state != SessionState.IDENTIFICATION:
        return None
    return jobs.enqueue_first_session(db, session=session, requested_by_id=run.created_by_id)


def rho_recorded(db: Session, *, session: TherapySession) -> list[TuningRecord]:
    """After the rho values were set: give the session the gains prepared for it, if any, and
    re-tune those that were tuned for other rho values (:func:`retune_for_today`)."""
    attached = modeling.attach_prepared_tuning(db, session=session)
    retune_for_today(db, session=session)
    return attached


def tuning_stored(db: Session, *, record: TuningRecord) -> Job | None:
    """After a worker stored a tuning result: if it went to a session already at the tuning
    step with other rho values, re-tune it for today (:func:`retune_for_today`)."""
    if record.session_id is None:
        return None
    session = db.get(TherapySession, record.session_id)
    return retune_for_today(db, session=session) if session is not None else None


def retune_for_today(db: Session, *, session: TherapySession) -> Job | None:
    """Queue the tuning of the references whose newest gains were tuned for another PW0 or PW
    bound than this session's (:func:`modeling.stale_references`), on the model they were tuned
    on, at today's rho_min and bound, with the session's tuning settings; None when every
    reference is tuned for today (or the session is not at the tuning step)."""
    if session.state != SessionState.TUNING:
        return None
    stale = modeling.stale_references(db, session=session)
    if not stale:
        return None
    model_ids = {tr.model_version_id for tr in stale}
    params: dict[str, Any] = {"references": sorted(tr.reference for tr in stale),
                              "target": "current"}
    if len(model_ids) == 1 and None not in model_ids:
        params["model_version_id"] = model_ids.pop()
    return jobs.enqueue(db, kind="tune_gains", patient=session.patient,
                        requested_by_id=session.clinician_id, session_id=session.id,
                        params=params)


def session_closed(db: Session, *, session: TherapySession) -> Job | None:
    """After a session closed: prepare the next session if the patient has training data."""
    if not jobs.training_run_ids(db, patient_id=session.patient_id):
        return None
    return jobs.enqueue_next_session(db, session=session, requested_by_id=session.clinician_id)
