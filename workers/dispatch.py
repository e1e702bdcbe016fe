"""Sending job tasks to the broker, after the transaction that created the job commits.

A task sent before the commit could reach a worker before its job row exists, and a task of a
transaction that rolls back would name a job that never existed; so the ids wait on the
SQLAlchemy session and go out from its ``after_commit`` event. Sending never raises into the
caller: with the broker down the job stays queued, and a worker's sweep sends it again later
(:mod:`workers.sweeper`).
"""

from __future__ import annotations

import logging
import uuid
from typing import Any

from sqlalchemy import event
from sqlalchemy.orm import Session

log = logging.getLogger(__name__)

TASK_NAME = "nmes.run_job"
_PENDING = "nmes_jobs_to_send"
_LISTENING = "nmes_jobs_listening"
PUBLISH_RETRY = {"max_retries": 2, "interval_start": 0.0, "interval_step": 0.2,
                 "interval_max": 0.5}
"""Retry a publish briefly only: the caller is usually a web request."""


def new_task_id() -> str:
    """A Celery task id chosen before sending, so the job row can carry it."""
    return str(uuid.uuid4())


def send_job(job_id: int, *, task_id: str | None = None) -> bool:
    """Send the task that runs job ``job_id``; False (logged) if the broker refused it."""
    from workers.app import app

    try:
        app.send_task(TASK_NAME, args=[int(job_id)], task_id=task_id or new_task_id(),
                      retry=True, retry_policy=PUBLISH_RETRY)
    except Exception:  # the broker is down or misconfigured: the job stays queued
        log.exception("could not send job %s to the broker; it stays queued", job_id)
        return False
    return True


def send_after_commit(db: Session, *, job_id: int, task_id: str) -> None:
    """Send job ``job_id`` once ``db`` commits (dropped if it rolls back)."""
    db.info.setdefault(_PENDING, []).append((job_id, task_id))
    if not db.info.get(_LISTENING):
        event.listen(db, "after_commit", _send_pending)
        event.listen(db, "after_rollback", _drop_pending)
        db.info[_LISTENING] = True


def _send_pending(db: Session, *_: Any) -> None:
    pending: list[tuple[int, str]] = db.info.pop(_PENDING, [])
    for job_id, task_id in pending:
        send_job(job_id, task_id=task_id)


def _drop_pending(db: Session, *_: Any) -> None:
    db.info.pop(_PENDING, None)
