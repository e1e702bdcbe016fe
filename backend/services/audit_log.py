"""The audit log as an admin reads it: filtered, newest first, one page at a time.

Pages are keyset pages on the entry id (ids grow with time, ``backend.audit`` appends them in
order): ``before_id`` gives the page of entries older than that id, ``after_id`` the page of
entries newer than it; the answer says whether there is an older and a newer page, with the
cursor of each. Keyset pages stay fast on a long log (no OFFSET scan) and stable while new
entries are appended.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import ColumnElement, func, select
from sqlalchemy.orm import Session

from backend.errors import InvalidError
from backend.models import AuditEntry

PAGE_DEFAULT = 50
"""Entries per page unless asked otherwise."""
PAGE_MAX = 500
"""The most entries one page may hold."""
ACTION_PATTERN = r"^[a-z_]{0,20}$"
"""What an action filter may be (audited actions are lower-case words: read, create, ...;
empty = any)."""
RESOURCE_PATTERN = r"^[a-z_]{0,40}$"
"""What a resource filter may be (patient, session, run, user, ...)."""
ACTOR_MAX_CHARS = 200
ACTIONS = ("read", "create", "update", "delete", "void", "import", "export", "denied", "login",
           "login_failed", "login_throttled", "logout", "role_change", "password_reset",
           "activate", "deactivate", "revoke", "rotate_token", "override_rest")
"""The actions the backend audits (offered as suggestions by the audit page's filter;
tests/api/test_audit_paging.py checks that the backend writes no other)."""


@dataclass(frozen=True)
class AuditFilter:
    """Which entries to show.

    Attributes
    ----------
    actor : part of the actor's name (user name, device name), any case.
    action, resource : exact action / resource.
    patient_id : entries about this patient.
    since, until : from the first to the last day (UTC), both included.
    """

    actor: str | None = None
    action: str | None = None
    resource: str | None = None
    patient_id: int | None = None
    since: dt.date | None = None
    until: dt.date | None = None

    def __post_init__(self) -> None:
        if self.since and self.until and self.since > self.until:
            raise InvalidError(f"the date range is empty: since {self.since.isoformat()} is "
                               f"after until {self.until.isoformat()}")

    def conditions(self) -> list[ColumnElement[bool]]:
        """The SQL conditions of this filter."""
        out: list[ColumnElement[bool]] = []
        if self.actor:
            out.append(func.lower(AuditEntry.actor_name).contains(self.actor.lower(),
                                                                  autoescape=True))
        if self.action:
            out.append(AuditEntry.action == self.action)
        if self.resource:
            out.append(AuditEntry.resource == self.resource)
        if self.patient_id is not None:
            out.append(AuditEntry.patient_id == self.patient_id)
        if self.since:
            out.append(AuditEntry.at >= _day_start(self.since))
        if self.until:
            out.append(AuditEntry.at < _day_start(self.until + dt.timedelta(days=1)))
        return out

    def params(self) -> dict[str, str]:
        """The filter as query parameters (for the links to the next pages)."""
        values = {"actor": self.actor, "action": self.action, "resource": self.resource,
                  "patient_id": self.patient_id, "since": self.since, "until": self.until}
        return {k: v.isoformat() if isinstance(v, dt.date) else str(v)
                for k, v in values.items() if v not in (None, "")}


@dataclass
class AuditPage:
    """One page of entries, newest first, and the cursors of the pages around it."""

    entries: list[AuditEntry]
    limit: int
    older_before_id: int | None = None
    """``before_id`` of the next older page, None when this page holds the oldest entry."""
    newer_after_id: int | None = None
    """``after_id`` of the next newer page, None when this page holds the newest entry."""
    filter: AuditFilter = field(default_factory=AuditFilter)


def _day_start(day: dt.date) -> dt.datetime:
    return dt.datetime.combine(day, dt.time.min, tzinfo=dt.UTC)


def audit_page(db: Session, query: AuditFilter, *, limit: int = PAGE_DEFAULT,
               before_id: int | None = None, after_id: int | None = None) -> AuditPage:
    """A page of the audit entries that match ``query``, newest first.

    Parameters
    ----------
    db : the database session.
    query : the filter.
    limit : entries per page, 1 to :data:`PAGE_MAX`.
    before_id, after_id : at most one: the page of entries older than ``before_id`` (ids
        below it), or of entries newer than ``after_id``; neither: the newest page.

    Returns
    -------
    The entries and the cursors of the older and the newer page (None where there is none).

    Raises
    ------
    InvalidError
        Both cursors given, or a limit out of range (the API refuses it with 422 first).
    """
    if before_id is not None and after_id is not None:
        raise InvalidError("give before_id or after_id, not both")
    if not 1 <= limit <= PAGE_MAX:
        raise InvalidError(f"limit must be in [1, {PAGE_MAX}], got {limit}")
    where = query.conditions()
    if after_id is not None:
        stmt = select(AuditEntry).where(*where, AuditEntry.id > after_id)
        rows = list(db.scalars(stmt.order_by(AuditEntry.id.asc()).limit(limit + 1)))
        more_newer = len(rows) > limit
        entries = rows[:limit][::-1]
        more_older = bool(entries) and _exists(db, where, AuditEntry.id < entries[-1].id)
    else:
        stmt = select(AuditEntry).where(*where)
        if before_id is not None:
            stmt = stmt.where(AuditEntry.id < before_id)
        rows = list(db.scalars(stmt.order_by(AuditEntry.id.desc()).limit(limit + 1)))
        more_older = len(rows) > limit
        entries = rows[:limit]
        more_newer = before_id is not None and bool(entries) and _exists(
            db, where, AuditEntry.id > entries[0].id)
    return AuditPage(entries=entries, limit=limit, filter=query,
                     older_before_id=entries[-1].id if more_older else None,
                     newer_after_id=entries[0].id if more_newer else None)


POLLED_RESOURCES = frozenset({"job", "job_list", "run", "run_list", "samples", "live"})
"""What the pages poll while they follow a job or a run (jobs.js, runner.js): consecutive
reads of one of these by one actor are folded on the audit page."""


def fold_repeated_reads(entries: list[AuditEntry]) -> list[dict[str, Any]]:
    """The rows of the audit page: runs of consecutive ``read`` entries of one actor on one
    polled resource (:data:`POLLED_RESOURCES`; a page following a job: "read job 4" seven
    times in a row) folded into one row, every other entry a row of its own.

    Parameters
    ----------
    entries : a page of entries, newest first.

    Returns
    -------
    Per row: ``entry`` (the newest of the run), ``count``, ``first_at`` (when the oldest of
    the run was written), ``ids`` (every folded id) and ``detail`` (the entry's detail as
    ``(key, value in words)`` pairs).
    """
    rows: list[dict[str, Any]] = []
    for e in entries:
        last = rows[-1] if rows else None
        key = (e.actor_kind, e.actor_name, e.action, e.resource, e.resource_id, e.patient_id)
        if last is not None and e.action == "read" and e.resource in POLLED_RESOURCES \
                and last["key"] == key:
            last["count"] += 1
            last["first_at"] = e.at
            last["ids"].append(e.id)
            continue
        rows.append({"key": key, "entry": e, "count": 1, "first_at": e.at, "ids": [e.id],
                     "detail": detail_pairs(e.detail)})
    return rows


def detail_pairs(detail: dict[str, Any] | None) -> list[tuple[str, str]]:
    """An entry's detail for reading: ``(key with spaces, value)`` pairs; lists joined with
    commas, nested objects as ``key=value`` lists, empty values left out."""
    def words(v: Any) -> str:
        if isinstance(v, dict):
            return ", ".join(f"{k}={words(x)}" for k, x in v.items())
        if isinstance(v, list | tuple):
            return ", ".join(words(x) for x in v)
        return str(v)

    return [(k.replace("_", " "), words(v)) for k, v in (detail or {}).items()
            if v not in (None, "", [], {})]


def _exists(db: Session, where: list[ColumnElement[bool]], extra: ColumnElement[bool]) -> bool:
    return db.scalar(select(AuditEntry.id).where(*where, extra).limit(1)) is not None
