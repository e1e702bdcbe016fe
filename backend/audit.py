"""Append-only, keyed hash chain of every access to patient data and every security event.

Entries are queued on the SQLAlchemy session (:func:`record`) and written just before it
commits, in the same transaction as the access they describe. The single ``audit_head`` row is
updated first, which locks it (a row lock on PostgreSQL, the write lock on SQLite), so
concurrent writers in any number of processes append one after the other. Each entry stores
``hash = HMAC-SHA256(key, prev_hash + canonical JSON of its content)`` with a key that is not
in the database (``AUDIT_KEY``, else derived from ``SECRET_KEY``), and ids are consecutive:
a changed, removed or appended-by-hand row breaks the chain, and without the key nobody can
compute a new one. After a commit, at most every ``NMES_AUDIT_CHECKPOINT_S``, a process
appends a signed checkpoint (last id and hash) to a file outside the database
(:func:`write_checkpoint`), so that deleting rows and resetting the head is found too.
:func:`verify_chain` checks both and names the first broken entry.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, cast

from sqlalchemy import Table, bindparam, insert, select, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session, sessionmaker

from backend.models import AuditEntry, AuditHead, utcnow

GENESIS_HASH = "0" * 64
_PENDING = "audit_pending"
_CHAIN = "audit_chain"
_COMMITTED = "audit_committed_head"
_last_checkpoint: dict[Path, float] = {}


class ChainSettings(Protocol):
    """What the chain needs of :class:`backend.settings.Settings`."""

    @property
    def audit_hmac_key(self) -> bytes: ...

    audit_anchor_path: Path | None
    audit_checkpoint_s: float


@dataclass(frozen=True)
class Chain:
    """The chain's key and its anchor file (checkpoints outside the database)."""

    key: bytes
    anchor_path: Path | None = None
    checkpoint_s: float = 30.0

    @classmethod
    def from_settings(cls, settings: ChainSettings) -> Chain:
        """The chain of an app or worker process."""
        return cls(key=settings.audit_hmac_key, anchor_path=settings.audit_anchor_path,
                   checkpoint_s=settings.audit_checkpoint_s)


def chain_of(db: Session) -> Chain:
    """The chain configured on ``db``'s session factory (:func:`install`)."""
    chain = db.info.get(_CHAIN)
    if not isinstance(chain, Chain):
        raise RuntimeError("audit entries need a session from a factory set up by "
                           "backend.audit.install (the chain's key)")
    return chain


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


def entry_hash(key: bytes, prev_hash: str, content: dict[str, Any]) -> str:
    """HMAC-SHA256 (hex) under ``key`` of the previous hash and the canonical JSON of
    ``content``."""
    canonical = json.dumps(content, sort_keys=True, separators=(",", ":"), default=str)
    return hmac.new(key, (prev_hash + canonical).encode("utf-8"), hashlib.sha256).hexdigest()


def _content(row: dict[str, Any]) -> dict[str, Any]:
    keys = ("id", "actor_kind", "actor_id", "actor_name", "action", "resource", "resource_id",
            "patient_id", "ip", "detail")
    content = {k: row[k] for k in keys}
    content["at"] = row["at"].isoformat(timespec="microseconds")
    return content


_ENTRIES, _HEAD = cast(Table, AuditEntry.__table__), cast(Table, AuditHead.__table__)
# Core statements on the tables, built once, run on the session's connection: the ORM's bulk
# insert and update paths cost more CPU than the three statements themselves, once a request
_LOCK_HEAD = (update(_HEAD).where(_HEAD.c.id == 1).values(last_id=_HEAD.c.last_id)
              .returning(_HEAD.c.last_id, _HEAD.c.last_hash))
"""Lock the head row and read it, in one statement (a no-op UPDATE ... RETURNING)."""
_INSERT_ENTRIES = insert(_ENTRIES)
_SET_HEAD = (update(_HEAD).where(_HEAD.c.id == 1)
             .values(last_id=bindparam("new_last_id"), last_hash=bindparam("new_last_hash")))


def _lock_head(db: Session) -> tuple[int, str]:
    head = db.connection().execute(_LOCK_HEAD).first()
    if head is None:
        # the migration creates the head; this covers a database emptied by hand (tests)
        dialect = db.get_bind().dialect.name
        ins = (pg_insert if dialect == "postgresql" else sqlite_insert)(AuditHead)
        db.execute(ins.values(id=1, last_id=0, last_hash=GENESIS_HASH).on_conflict_do_nothing())
        head = db.connection().execute(_LOCK_HEAD).one()
    return int(head.last_id), str(head.last_hash)


def flush_pending(db: Session) -> None:
    """Write the queued entries of ``db`` (called before each commit)."""
    pending: list[dict[str, Any]] = db.info.pop(_PENDING, [])
    if not pending:
        return
    key = chain_of(db).key
    last_id, last_hash = _lock_head(db)
    rows = []
    for entry in pending:
        last_id += 1
        row = {**entry, "id": last_id, "prev_hash": last_hash}
        last_hash = entry_hash(key, last_hash, _content(row))
        row["hash"] = last_hash
        rows.append(row)
    conn = db.connection()
    conn.execute(_INSERT_ENTRIES, rows)
    conn.execute(_SET_HEAD, {"new_last_id": last_id, "new_last_hash": last_hash})
    loaded = db.identity_map.get(db.identity_key(AuditHead, 1))
    if loaded is not None:  # the session read the head before (verify_chain): not stale
        db.expire(loaded)
    db.info[_COMMITTED] = (last_id, last_hash)


def record_now(db: Session, **entry: Any) -> None:
    """Write one entry at once, in its own transaction on ``db``'s database.

    For what must stay in the log although the request's own transaction is rolled back: an
    access that was refused. Takes the keyword arguments of :func:`record`.
    """
    chain = chain_of(db)
    with Session(bind=db.get_bind(), info={_CHAIN: chain}) as own:
        record(own, **entry)
        flush_pending(own)
        own.commit()
        _after_commit(own)


def _discard_pending(db: Session, *_: Any) -> None:
    db.info.pop(_PENDING, None)
    db.info.pop(_COMMITTED, None)


def _after_commit(db: Session) -> None:
    head = db.info.pop(_COMMITTED, None)
    chain = db.info.get(_CHAIN)
    if head is None or not isinstance(chain, Chain) or chain.anchor_path is None:
        return
    now = time.monotonic()
    if now - _last_checkpoint.get(chain.anchor_path, -1e18) >= chain.checkpoint_s:
        write_checkpoint(chain, last_id=head[0], last_hash=head[1])
        _last_checkpoint[chain.anchor_path] = now


def install(factory: sessionmaker[Session], settings: ChainSettings) -> None:
    """Write queued entries before every commit of sessions made by ``factory``, with the
    chain of ``settings``, and checkpoints after commits."""
    from sqlalchemy import event

    factory.configure(info={_CHAIN: Chain.from_settings(settings)})
    event.listen(factory, "before_commit", flush_pending)
    event.listen(factory, "after_commit", _after_commit)
    event.listen(factory, "after_rollback", _discard_pending)


def _checkpoint_sig(key: bytes, at: str, last_id: int, last_hash: str) -> str:
    message = f"nmes-audit-checkpoint|{at}|{last_id}|{last_hash}".encode()
    return hmac.new(key, message, hashlib.sha256).hexdigest()


def write_checkpoint(chain: Chain, *, last_id: int, last_hash: str) -> None:
    """Append one signed checkpoint line to the anchor file (one ``write`` in append mode)."""
    if chain.anchor_path is None:
        return
    at = utcnow().isoformat(timespec="microseconds")
    line = json.dumps({"at": at, "last_id": last_id, "last_hash": last_hash,
                       "sig": _checkpoint_sig(chain.key, at, last_id, last_hash)}) + "\n"
    chain.anchor_path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(chain.anchor_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
    try:
        os.write(fd, line.encode("utf-8"))
    finally:
        os.close(fd)


def checkpoint_now(db: Session) -> dict[str, Any]:
    """Write a checkpoint of the database's current head (``nmes audit checkpoint``, cron)."""
    head = db.get(AuditHead, 1)
    last_id, last_hash = (head.last_id, head.last_hash) if head else (0, GENESIS_HASH)
    write_checkpoint(chain_of(db), last_id=last_id, last_hash=last_hash)
    return {"last_id": last_id, "last_hash": last_hash}


def read_checkpoints(chain: Chain) -> tuple[dict[int, str], str | None]:
    """The anchor file's checkpoints (entry id -> hash), or the first bad line and why."""
    points: dict[int, str] = {}
    if chain.anchor_path is None or not chain.anchor_path.exists():
        return points, None
    for n, line in enumerate(chain.anchor_path.read_text("utf-8").splitlines(), start=1):
        try:
            cp = json.loads(line)
            at, last_id, last_hash, sig = cp["at"], int(cp["last_id"]), cp["last_hash"], cp["sig"]
        except (ValueError, KeyError, TypeError):
            return points, f"checkpoint line {n} of {chain.anchor_path} is not a checkpoint"
        if not hmac.compare_digest(str(sig), _checkpoint_sig(chain.key, at, last_id, last_hash)):
            return points, f"checkpoint line {n} of {chain.anchor_path} has a wrong signature"
        if points.get(last_id, last_hash) != last_hash:
            return points, f"checkpoint line {n} contradicts an earlier one for entry {last_id}"
        points[last_id] = last_hash
    return points, None


def verify_chain(db: Session, *, batch: int = 2000) -> dict[str, Any]:
    """Check every entry's HMAC, the head and the checkpoints; ``ok`` or the first broken
    entry and why."""
    chain = chain_of(db)
    points, bad_anchor = read_checkpoints(chain)
    if bad_anchor:
        return _broken(None, 0, bad_anchor, len(points))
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
                return _broken(e.id, n, f"entry {expected_id} is missing before entry {e.id}",
                               len(points))
            if e.prev_hash != prev_hash:
                return _broken(e.id, n, "prev_hash does not match the previous entry",
                               len(points))
            if not hmac.compare_digest(entry_hash(chain.key, prev_hash, _content(row)),
                                       e.hash):
                return _broken(e.id, n, "content does not match its keyed hash (altered)",
                               len(points))
            if points.get(e.id, e.hash) != e.hash:
                return _broken(e.id, n, f"entry {e.id} differs from its checkpoint (the chain "
                               "was rewritten)", len(points))
            prev_hash, expected_id, last_seen, n = e.hash, e.id + 1, e.id, n + 1
    head = db.get(AuditHead, 1)
    head_id, head_hash = (head.last_id, head.last_hash) if head else (0, GENESIS_HASH)
    if head_id != last_seen or head_hash != prev_hash:
        return _broken(last_seen + 1, n, f"the chain ends at entry {last_seen} but the head "
                       f"records entry {head_id} (rows removed at the end)", len(points))
    beyond = max(points, default=0)
    if beyond > last_seen:
        return _broken(last_seen + 1, n, f"a checkpoint records entry {beyond} but the chain "
                       f"ends at entry {last_seen} (rows removed and the head reset)",
                       len(points))
    return {"ok": True, "n_entries": n, "first_broken_id": None, "reason": None,
            "n_checkpoints": len(points)}


def _broken(entry_id: int | None, n_ok: int, reason: str, n_checkpoints: int) -> dict[str, Any]:
    return {"ok": False, "n_entries": n_ok, "first_broken_id": entry_id, "reason": reason,
            "n_checkpoints": n_checkpoints}
