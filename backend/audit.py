"""Append-only, hash-chained audit log of every read and write of patient data.

Entries are queued on the SQLAlchemy session (:func:`record`) and written just before it
commits, in the same transaction as the access they describe. The single ``audit_head`` row is
updated first, which locks it (a row lock on PostgreSQL, the write lock on SQLite), so
concurrent writers in any number of processes append one after the other. Each entry stores
``hash = sha256(prev_hash + canonical JSON of its content)`` and ids are consecutive, so a
changed, removed or appended-by-hand row breaks the chain; :func:`verify_chain` finds the
first broken one.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

from sqlalchemy import insert, select, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session, sessionmaker

from backend.models import AuditEntry, AuditHead, utcnow

GENESIS_HASH = "0" * 64
_PENDING = "audit_pending"


@dataclass(frozen=True)
class Actor:
    """Who accessed: ``kind`` user, device or anonymous, with id, name and client address."""

    kind: str
    id: int | None
    name: str
    ip: str = ""


def record(
    db: Session, *, actor: Actor, action: str, resource: str, resource_id: object = "",
    patient_id: int | None = None, detail: dict[str, Any] | None = None,
) -> None:
    """Queue one audit entry; it is written when ``db`` commits (and dropped on rollback).

    Parameters
    ----------
    action
        ``read``, ``create``, ``update``, ``delete``, ``export``, ``import`` ...
    resource
        The kind of object (``patient``, ``session``, ``run``, ``samples`` ...).
    """
    db.info.setdefault(_PENDING, []).append({
        "at": utcnow(), "actor_kind": actor.kind, "actor_id": actor.id,
        "actor_name": actor.name, "action": action, "resource": resource,
        "resource_id": str(resource_id), "patient_id": patient_id, "ip": actor.ip,
        "detail": detail or {},
    })


def entry_hash(prev_hash: str, content: dict[str, Any]) -> str:
    """SHA-256 (hex) of the previous hash followed by the canonical JSON of ``content``."""
    canonical = json.dumps(content, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256((prev_hash + canonical).encode("utf-8")).hexdigest()


def _content(row: dict[str, Any]) -> dict[str, Any]:
    keys = ("id", "actor_kind", "actor_id", "actor_name", "action", "resource", "resource_id",
            "patient_id", "ip", "detail")
    content = {k: row[k] for k in keys}
    content["at"] = row["at"].isoformat(timespec="microseconds")
    return content


def _lock_head(db: Session) -> tuple[int, str]:
    lock = update(AuditHead).where(AuditHead.id == 1).values(last_id=AuditHead.last_id)
    if db.execute(lock).rowcount == 0:  # type: ignore[attr-defined]
        # the migration creates the head; this covers a database emptied by hand (tests)
        dialect = db.get_bind().dialect.name
        ins = (pg_insert if dialect == "postgresql" else sqlite_insert)(AuditHead)
        db.execute(ins.values(id=1, last_id=0, last_hash=GENESIS_HASH).on_conflict_do_nothing())
        db.execute(lock)
    head = db.execute(select(AuditHead.last_id, AuditHead.last_hash)
                      .where(AuditHead.id == 1)).one()
    return int(head.last_id), str(head.last_hash)


def flush_pending(db: Session) -> None:
    """Write the queued entries of ``db`` (called before each commit)."""
    pending: list[dict[str, Any]] = db.info.pop(_PENDING, [])
    if not pending:
        return
    last_id, last_hash = _lock_head(db)
    rows = []
    for entry in pending:
        last_id += 1
        row = {**entry, "id": last_id, "prev_hash": last_hash}
        last_hash = entry_hash(last_hash, _content(row))
        row["hash"] = last_hash
        rows.append(row)
    db.execute(insert(AuditEntry), rows)
    db.execute(update(AuditHead).where(AuditHead.id == 1)
               .values(last_id=last_id, last_hash=last_hash))


def record_now(db: Session, **entry: Any) -> None:
    """Write one entry at once, in its own transaction on ``db``'s database.

    For what must stay in the log although the request's own transaction is rolled back: an
    access that was refused. Takes the keyword arguments of :func:`record`.
    """
    with Session(bind=db.get_bind()) as own:
        record(own, **entry)
        flush_pending(own)
        own.commit()


def _discard_pending(db: Session, *_: Any) -> None:
    db.info.pop(_PENDING, None)


def install(factory: sessionmaker[Session]) -> None:
    """Write queued entries before every commit of sessions made by ``factory``."""
    from sqlalchemy import event

    event.listen(factory, "before_commit", flush_pending)
    event.listen(factory, "after_rollback", _discard_pending)


def verify_chain(db: Session, *, batch: int = 2000) -> dict[str, Any]:
    """Check every entry and the head; ``ok`` or the first broken entry and why."""
    expected_id, prev_hash, n = 1, GENESIS_HASH, 0
    last_seen = 0
    while True:
        rows = db.execute(select(AuditEntry).where(AuditEntry.id > last_seen)
                          .order_by(AuditEntry.id).limit(batch)).scalars().all()
        if not rows:
            break
        for e in rows:
            row = {c: getattr(e, c) for c in ("id", "at", "actor_kind", "actor_id", "actor_name",
                                              "action", "resource", "resource_id", "patient_id",
                                              "ip", "detail")}
            if e.id != expected_id:
                return _broken(e.id, n, f"entry {expected_id} is missing before entry {e.id}")
            if e.prev_hash != prev_hash:
                return _broken(e.id, n, "prev_hash does not match the previous entry")
            if entry_hash(prev_hash, _content(row)) != e.hash:
                return _broken(e.id, n, "content does not match its hash (altered)")
            prev_hash, expected_id, last_seen, n = e.hash, e.id + 1, e.id, n + 1
    head = db.get(AuditHead, 1)
    head_id, head_hash = (head.last_id, head.last_hash) if head else (0, GENESIS_HASH)
    if head_id != last_seen or head_hash != prev_hash:
        return _broken(last_seen + 1, n, f"the chain ends at entry {last_seen} but the head "
                       f"records entry {head_id} (rows removed at the end)")
    return {"ok": True, "n_entries": n, "first_broken_id": None, "reason": None}


def _broken(entry_id: int, n_ok: int, reason: str) -> dict[str, Any]:
    return {"ok": False, "n_entries": n_ok, "first_broken_id": entry_id, "reason": reason}
