"""Cross-domain reactions, called by the entry points (routers, demo seed) after a state change.

The domain services change one thing each (a run, a session) and know nothing of jobs; what
one change sets off in another domain lives here, in one place:

- a run finalised (:func:`run_finalized`): a stored identification run queues the first
  session's preparation (train, then tune both references for this session);
- rho recorded (:func:`rho_recorded`): a later session reaching tuning takes the gains that
  were prepared for it when the previous session closed;
- a session closed (:func:`session_closed`): the next session's preparation is queued
  (retrain on all past data, tune both references with the later-session settings).

Each reaction is idempotent (queueing is deduplicated by the job's identity, attaching takes
only unattached results), so an entry point may call it after every change of its object.
"""

from __future__ import annotations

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
    """After the rho values were set: give the session the gains prepared for it, if any."""
    return modeling.attach_prepared_tuning(db, session=session)


def session_closed(db: Session, *, session: TherapySession) -> Job | None:
    """After a session closed: prepare the next session if the patient has training data."""
    if not jobs.training_run_ids(db, patient_id=session.patient_id):
        return None
    return jobs.enqueue_next_session(db, session=session, requested_by_id=session.clinician_id)
