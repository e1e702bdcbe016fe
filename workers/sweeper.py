"""Recovery of jobs whose worker died or whose message was lost.

Every worker process runs :func:`sweep` at start and then every ``sweep_interval_s``:

- a ``running`` job whose heartbeat is older than the lease lost its worker (killed, machine
  gone). It is put back to ``queued`` and sent again (or marked cancelled if a cancel was
  asked, or failed when it used up its attempts). With the filesystem broker this is the only
  way back, since a message is gone once a worker read it; with Redis or RabbitMQ the broker
  also redelivers the unacknowledged message, and whichever copy comes first runs the job.
- a ``queued`` job untouched for ``requeue_after_s`` is sent again, in case its message was
  lost (a broker down when it was queued).

Each change is a conditional UPDATE, so several workers sweeping at once act on a job once; a
copy of a message that finds its job taken or done does nothing (:mod:`workers.attempt`).
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
from collections.abc import Callable
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from backend.models import Job, utcnow
from workers.config import WorkerSettings

log = logging.getLogger(__name__)

SendFn = Callable[[int], Any]


def sweep(factory: sessionmaker[Session], settings: WorkerSettings,
          send: SendFn) -> dict[str, list[int]]:
    """One pass; returns the ids requeued, resent, cancelled and failed."""
    out: dict[str, list[int]] = {"requeued": [], "resent": [], "cancelled": [], "failed": []}
    now = utcnow()
    stale_cutoff = now - dt.timedelta(seconds=settings.job_lease_s)
    with factory() as db, db.begin():
        stale = db.execute(select(Job.id, Job.attempts, Job.cancel_requested, Job.progress)
                           .where(Job.state == "running", Job.updated_at < stale_cutoff)).all()
        for job in stale:
            action, values = _recovery(job, settings, now)
            res = db.execute(update(Job).where(Job.id == job.id, Job.state == "running",
                                               Job.updated_at < stale_cutoff).values(**values))
            if res.rowcount == 1:  # type: ignore[attr-defined]
                out[action].append(job.id)
        queued_cutoff = now - dt.timedelta(seconds=settings.requeue_after_s)
        forgotten = db.scalars(select(Job.id).where(
            Job.state == "queued", Job.cancel_requested.is_(False),
            Job.updated_at < queued_cutoff)).all()
        for job_id in forgotten:
            res = db.execute(update(Job).where(Job.id == job_id, Job.state == "queued",
                                               Job.updated_at < queued_cutoff)
                             .values(updated_at=now))
            if res.rowcount == 1:  # type: ignore[attr-defined]
                out["resent"].append(job_id)
    for job_id in out["requeued"] + out["resent"]:
        send(job_id)
    if any(out.values()):
        log.warning("sweep: %s", {k: v for k, v in out.items() if v})
    return out


def _recovery(job: Any, settings: WorkerSettings, now: dt.datetime
              ) -> tuple[str, dict[str, Any]]:
    if job.cancel_requested:
        return "cancelled", {"state": "cancelled", "finished_at": now, "updated_at": now,
                             "error": "cancelled; its worker had stopped responding"}
    if job.attempts >= settings.max_attempts:
        return "failed", {"state": "failed", "finished_at": now, "updated_at": now,
                          "error": f"its worker stopped responding {job.attempts} times; "
                                   "gave up"}
    progress = {**(job.progress or {}), "phase": "queued again",
                "requeued_at": now.isoformat(),
                "requeued_reason": f"no heartbeat for {settings.job_lease_s:g} s: its worker "
                                   "stopped"}
    return "requeued", {"state": "queued", "worker": None, "updated_at": now,
                        "progress": progress}


class Sweeper:
    """Runs :func:`sweep` in a daemon thread of a worker process."""

    def __init__(self, factory: sessionmaker[Session], settings: WorkerSettings,
                 send: SendFn) -> None:
        self.factory, self.settings, self.send = factory, settings, send
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="nmes-sweeper", daemon=True)

    def start(self) -> None:
        """Start sweeping (first pass at once)."""
        self._thread.start()

    def stop(self) -> None:
        """Stop after the current pass."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                sweep(self.factory, self.settings, self.send)
            except Exception:  # keep sweeping through database restarts
                log.exception("sweep failed")
            self._stop.wait(self.settings.sweep_interval_s)
