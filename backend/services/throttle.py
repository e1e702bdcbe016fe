"""Login throttling: counters of failed password checks, and the checks in flight
(see docs/security.md).

Three fixed-window counters take part in every login: the pair (username, client address),
the client address over every username (password spraying) and the username over every
address (the ceiling). A counter counts **failed password checks** only: an attempt whose
check is still running is a :class:`~backend.models.LoginCheck` row, not a failure, so
parallel right passwords (a clinic's clinicians behind one proxy address, or one user's
double click) never throttle each other.

A check is admitted (:func:`begin_check`) while, for each counter, failures plus the checks
in flight stay below the limit; the counter's row is locked first (``INSERT ... ON CONFLICT
DO UPDATE ... RETURNING``, the database's write lock on SQLite), so admissions in any number
of processes see each other: 30 parallel wrong passwords get at most ``pair_limit`` password
checks. An attempt that finds the room taken by checks in flight waits for them (their
outcome decides whether it is refused or checked); one that finds the failures at the limit
is refused (:class:`Refusal`, a 429) and counts nothing.

A refused attempt stops at the first counter over its limit, so an attacker at one address
fills only that pair's and that address's counters; reaching the username's ceiling takes
``user_limit / pair_limit`` addresses. A right password clears its pair, takes that pair's
failures off the address counter (a user who got in forgives their own typos there) and marks
the pair known (an ``ok:`` row): for :data:`KNOWN_PAIR_S` the address counter does not refuse
that username at that address, so failures of others at a clinic's one proxy address never
lock its clinicians out (their pair limit and ceiling still hold). Windows older than
``window_s`` are purged, and a check row older than :data:`CHECK_STALE_S` (left by a killed
process) no longer counts.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

from sqlalchemy import (
    Connection,
    Engine,
    and_,
    case,
    delete,
    func,
    literal,
    or_,
    select,
    update,
)
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from backend.models import LoginCheck, LoginThrottle, UTCDateTime, utcnow

CHECK_STALE_S = 60.0
"""A password check row older than this no longer counts as in flight (s): its process was
killed mid-check. A check takes well under a second (one Argon2 verification)."""

KNOWN_PAIR_S = 7 * 24 * 3600.0
"""A username that logged in with the right password from an address within this long (s) is
not refused there by the address counter (its pair limit and its ceiling still hold): a
clinic's clinicians behind one proxy address are not locked out by failures of others at it."""

KINDS = ("pair", "address", "user")
"""The counters, in the order they are checked and locked (one order: no deadlock)."""


@dataclass(frozen=True)
class Limits:
    """Failed logins allowed per window, by counter."""

    pair: int = 5
    address: int = 20
    user: int = 50
    window_s: int = 900


@dataclass(frozen=True)
class Refusal:
    """Why an attempt is refused: its ``kind`` of counter holds ``failures`` failed password
    checks (at least its ``limit``) in the window that ends in ``retry_after_s``."""

    kind: str
    failures: int
    limit: int
    retry_after_s: int


def counter_keys(username: str, ip: str) -> list[tuple[str, str]]:
    """(kind, key) of the counters of one attempt, in the order they are checked."""
    return [("pair", f"pair:{ip}|{username}"), ("address", f"addr:{ip}"),
            ("user", f"user:{username}")]


def known_key(username: str, ip: str) -> str:
    """Key of the row whose ``window_start`` is the pair's last right password."""
    return f"ok:{ip}|{username}"


_CHECK_COLUMN = {"pair": LoginCheck.pair_key, "address": LoginCheck.addr_key,
                 "user": LoginCheck.user_key}


def _insert(db: Session):  # type: ignore[no-untyped-def]
    return (pg_insert if db.get_bind().dialect.name == "postgresql" else sqlite_insert)(
        LoginThrottle)


def _lock(db: Session, key: str, now: dt.datetime, since: dt.datetime,
          add: int) -> tuple[int, dt.datetime]:
    """Lock ``key``'s counter (created, or restarted if its window is over), add ``add``
    failures; its failures and window start after."""
    stale = LoginThrottle.window_start < since
    stmt = _insert(db).values(key=key, attempts=add, window_start=now).on_conflict_do_update(
        index_elements=[LoginThrottle.key],
        set_={"attempts": case((stale, add), else_=LoginThrottle.attempts + add),
              "window_start": case((stale, literal(now, UTCDateTime())),
                                   else_=LoginThrottle.window_start)},
    ).returning(LoginThrottle.attempts, LoginThrottle.window_start)
    failures, start = db.execute(stmt).one()
    return int(failures), start


def begin_check(engine: Engine | Connection, *, username: str, ip: str,
                limits: Limits) -> int | Refusal | None:
    """Admit one password check, in its own committed transaction.

    Returns
    -------
    The id of the check's row (check the password, then call :func:`end_check`); a
    :class:`Refusal` (429: failures at a limit); or ``None``: checks in flight take the room
    left under a limit, try again when one of them ends.
    """
    now = utcnow()
    since = now - dt.timedelta(seconds=limits.window_s)
    live_since = now - dt.timedelta(seconds=CHECK_STALE_S)
    keys = counter_keys(username, ip)
    with Session(bind=engine) as db, db.begin():
        last_ok = db.scalar(select(LoginThrottle.window_start).where(
            LoginThrottle.key == known_key(username, ip)))
        known = last_ok is not None and last_ok >= now - dt.timedelta(seconds=KNOWN_PAIR_S)
        for kind, key in keys:
            if kind == "address" and known:
                continue
            failures, start = _lock(db, key, now, since, add=0)
            limit = getattr(limits, kind)
            if failures >= limit:
                ends = start + dt.timedelta(seconds=limits.window_s)
                return Refusal(kind, failures, limit,
                               max(1, math.ceil((ends - now).total_seconds())))
            in_flight = db.scalar(select(func.count()).select_from(LoginCheck).where(
                _CHECK_COLUMN[kind] == key, LoginCheck.started_at >= live_since)) or 0
            if failures + in_flight >= limit:
                return None
        check = LoginCheck(pair_key=keys[0][1], addr_key=keys[1][1], user_key=keys[2][1],
                           started_at=now)
        db.add(check)
        # purged rows another attempt has locked are skipped (PostgreSQL): waiting for them
        # while holding this attempt's counters could deadlock; a later purge takes them
        is_known = LoginThrottle.key.startswith("ok:")
        old = or_(and_(~is_known, LoginThrottle.window_start < since),
                  and_(is_known, LoginThrottle.window_start
                       < now - dt.timedelta(seconds=KNOWN_PAIR_S)))
        db.execute(delete(LoginThrottle).where(LoginThrottle.key.in_(
            select(LoginThrottle.key).where(old)
            .with_for_update(skip_locked=True).scalar_subquery())))
        db.execute(delete(LoginCheck).where(LoginCheck.id.in_(
            select(LoginCheck.id).where(LoginCheck.started_at < live_since)
            .with_for_update(skip_locked=True).scalar_subquery())))
        db.flush()
        return check.id


def end_check(engine: Engine | Connection, check_id: int, *, username: str, ip: str,
              failed: bool, limits: Limits) -> None:
    """End check ``check_id`` in its own committed transaction: a failure adds one to each
    counter; a right password clears the pair and takes its failures off the address."""
    now = utcnow()
    since = now - dt.timedelta(seconds=limits.window_s)
    (_, pair), (_, address), _user = keys = counter_keys(username, ip)
    with Session(bind=engine) as db, db.begin():
        if failed:
            for _, key in keys:
                _lock(db, key, now, since, add=1)
        else:
            forgiven = db.scalar(delete(LoginThrottle).where(LoginThrottle.key == pair)
                                 .returning(LoginThrottle.attempts)) or 0
            if forgiven:
                db.execute(update(LoginThrottle).where(LoginThrottle.key == address).values(
                    attempts=case((LoginThrottle.attempts > forgiven,
                                   LoginThrottle.attempts - forgiven), else_=0)))
            db.execute(_insert(db).values(key=known_key(username, ip), attempts=0,
                                          window_start=now).on_conflict_do_update(
                index_elements=[LoginThrottle.key], set_={"window_start": now}))
        db.execute(delete(LoginCheck).where(LoginCheck.id == check_id))
