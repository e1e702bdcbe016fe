"""Clinics, users, browser sessions (login/logout with throttling) and devices."""

from __future__ import annotations

import datetime as dt
import math
import random
import secrets
import time
from dataclasses import dataclass
from functools import lru_cache

from pwdlib import PasswordHash
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from backend.auth import DEVICE_TOKEN_PREFIX, new_token, token_digest
from backend.db import get_or_404
from backend.errors import (
    BusyError,
    ConflictError,
    InvalidError,
    ThrottledError,
    UnauthenticatedError,
)
from backend.models import DEFAULT_TIMEZONE, Clinic, Device, User, WebSession, utcnow
from backend.services import throttle
from backend.settings import Settings

ROLES = ("platform_admin", "admin", "clinician")
"""``platform_admin`` (every clinic), ``admin`` (one clinic's users and devices), ``clinician``."""


@lru_cache(maxsize=1)
def password_hasher() -> PasswordHash:
    """The Argon2 hasher (pwdlib's recommended parameters)."""
    return PasswordHash.recommended()


@lru_cache(maxsize=1)
def _dummy_hash() -> str:
    # verified against for unknown usernames, so both paths cost one Argon2 verification
    return password_hasher().hash(secrets.token_urlsafe(16))


def create_clinic(db: Session, *, name: str, timezone: str = DEFAULT_TIMEZONE,
                  rest_between_runs_s: float | None = None) -> Clinic:
    """Add a clinic (its pages show times in ``timezone``, an IANA name; its rest between
    runs defaults to ``NMES_REST_BETWEEN_RUNS_S``, the protocol's 3 min); 409 if the name is
    taken."""
    if db.scalar(select(Clinic).where(Clinic.name == name)):
        raise ConflictError(f"a clinic named {name!r} exists")
    rest = Settings().rest_between_runs_s if rest_between_runs_s is None else rest_between_runs_s
    clinic = Clinic(name=name, timezone=timezone, rest_between_runs_s=float(rest))
    db.add(clinic)
    db.flush()
    return clinic


def update_clinic(db: Session, *, clinic_id: int, timezone: str | None = None,
                  rest_between_runs_s: float | None = None) -> Clinic:
    """Change a clinic's settings (those given): the time zone its pages show times in (an
    IANA name, checked by the API's schema) and its rest between runs (s); 404 for an
    unknown clinic."""
    clinic = get_or_404(db, Clinic, clinic_id, "clinic")
    if timezone is not None:
        clinic.timezone = timezone
    if rest_between_runs_s is not None:
        clinic.rest_between_runs_s = float(rest_between_runs_s)
    db.flush()
    return clinic


def clinic_timezone(db: Session, *, clinic_id: int | None) -> str:
    """The IANA time zone of clinic ``clinic_id`` (:data:`DEFAULT_TIMEZONE` for none)."""
    clinic = db.get(Clinic, clinic_id) if clinic_id is not None else None
    return clinic.timezone if clinic is not None else DEFAULT_TIMEZONE


def list_clinics(db: Session, *, clinic_id: int | None = None) -> list[Clinic]:
    """Every clinic, or only ``clinic_id``."""
    stmt = select(Clinic).order_by(Clinic.id)
    return list(db.scalars(stmt if clinic_id is None else stmt.where(Clinic.id == clinic_id)))


def list_users(db: Session, *, clinic_id: int | None = None) -> list[User]:
    """Every user, or the users of ``clinic_id``."""
    stmt = select(User).order_by(User.id)
    return list(db.scalars(stmt if clinic_id is None else stmt.where(User.clinic_id == clinic_id)))


def list_devices(db: Session, *, clinic_id: int | None = None) -> list[Device]:
    """Every device, or the devices of ``clinic_id``."""
    stmt = select(Device).order_by(Device.id)
    return list(db.scalars(stmt if clinic_id is None
                           else stmt.where(Device.clinic_id == clinic_id)))


def get_clinic(db: Session, *, clinic_id: int) -> Clinic:
    """The clinic or 404."""
    return get_or_404(db, Clinic, clinic_id, "clinic")


def create_user(
    db: Session, *, username: str, password: str, role: str, clinic_id: int, full_name: str = "",
) -> User:
    """Add a user with an Argon2 password hash."""
    if role not in ROLES:
        raise InvalidError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    if len(password) < 8:
        raise InvalidError("password must have at least 8 characters")
    get_clinic(db, clinic_id=clinic_id)
    if db.scalar(select(User).where(User.username == username)):
        raise ConflictError(f"username {username!r} is taken")
    user = User(username=username, password_hash=password_hasher().hash(password), role=role,
                clinic_id=clinic_id, full_name=full_name)
    db.add(user)
    db.flush()
    return user


def get_user(db: Session, *, user_id: int) -> User:
    """The user or 404."""
    return get_or_404(db, User, user_id, "user")


def update_user(
    db: Session, *, user_id: int, password: str | None = None, role: str | None = None,
    is_active: bool | None = None, full_name: str | None = None,
) -> User:
    """Change a user's password, role, active flag or name; deactivation ends their sessions.

    The last active platform admin can be neither deactivated nor demoted (409): someone must
    be able to manage the clinics and their admins.
    """
    user = get_user(db, user_id=user_id)
    demoted = role is not None and role != "platform_admin" and user.role == "platform_admin"
    if user.role == "platform_admin" and user.is_active and (is_active is False or demoted):
        others = db.scalar(select(func.count()).select_from(User).where(
            User.role == "platform_admin", User.is_active.is_(True), User.id != user.id)) or 0
        if others == 0:
            raise ConflictError(f"{user.username!r} is the last active admin (platform): make "
                                "another user platform_admin first")
    if role is not None:
        if role not in ROLES:
            raise InvalidError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
        user.role = role
    if password is not None:
        if len(password) < 8:
            raise InvalidError("password must have at least 8 characters")
        user.password_hash = password_hasher().hash(password)
    if full_name is not None:
        user.full_name = full_name
    if is_active is not None:
        user.is_active = is_active
    if is_active is False or password is not None:
        db.execute(delete(WebSession).where(WebSession.user_id == user.id))
    db.flush()
    return user


@dataclass(frozen=True)
class LoginResult:
    """A new browser session: the cookie token (only here) and its CSRF token."""

    user: User
    session_token: str
    csrf_token: str
    expires_at: dt.datetime


CHECK_WAIT_S = 10.0
"""How long a login waits for the password checks in flight that take the room left under a
throttle limit (s); then 503 + Retry-After (nothing counted). A check takes well under 1 s."""
_CHECK_POLL_S = 0.1


def _throttled(refusal: throttle.Refusal, username: str, ip: str,
               window_s: int) -> ThrottledError:
    about = {"pair": f"for {username!r} from this address ({ip})",
             "address": f"from this address ({ip}) over all usernames",
             "user": f"for {username!r} over all addresses"}[refusal.kind]
    minutes = max(1, math.ceil(refusal.retry_after_s / 60))
    exc = ThrottledError(
        f"too many failed logins {about}: {refusal.failures} failed password checks within "
        f"{max(1, window_s // 60)} min (the limit is {refusal.limit}); this attempt was not "
        f"checked, try again in {minutes} min",
        retry_after_s=refusal.retry_after_s, failures=refusal.failures, limit=refusal.limit)
    exc.reason = f"{refusal.kind} limit"  # type: ignore[attr-defined]
    return exc


def login(
    db: Session, *, username: str, password: str, ip: str, max_age_s: int,
    limits: throttle.Limits | None = None,
) -> LoginResult:
    """Check the password and open a session; 429 when a throttle counter is full.

    The check is admitted first (:func:`.throttle.begin_check`: failed checks plus checks in
    flight under each limit, per username and address, per address and per username); an
    attempt that finds the room taken by checks in flight waits for them up to
    :data:`CHECK_WAIT_S` (then 503). Only a wrong password, an unknown username or an
    inactive user counts as a failure. Failures raise :class:`UnauthenticatedError` with a
    ``reason`` attribute for the audit (``unknown user``, ``wrong password``, ``inactive``);
    the message never tells them apart.
    """
    limits = limits or throttle.Limits()
    engine = db.get_bind()
    deadline = time.monotonic() + CHECK_WAIT_S
    while True:
        admitted = throttle.begin_check(engine, username=username, ip=ip, limits=limits)
        if isinstance(admitted, throttle.Refusal):
            raise _throttled(admitted, username, ip, limits.window_s)
        if admitted is not None:
            break
        if time.monotonic() >= deadline:
            raise BusyError(f"other logins for {username!r} or from this address are being "
                            f"checked: nothing was checked, retry after 1 s", retry_after_s=1)
        time.sleep(_CHECK_POLL_S * random.uniform(0.5, 1.5))  # jitter: waiters do not poll in step
    failed = True
    try:
        user = db.scalar(select(User).where(User.username == username))
        ok = password_hasher().verify(password, user.password_hash if user else _dummy_hash())
        failed = user is None or not ok or not user.is_active
    finally:  # an error mid-check counts as a failure: it must not be a free check
        throttle.end_check(engine, admitted, username=username, ip=ip, failed=failed,
                           limits=limits)
    if failed:
        exc = UnauthenticatedError("wrong username or password")
        exc.reason = ("unknown user" if user is None else  # type: ignore[attr-defined]
                      "wrong password" if not ok else "inactive")
        raise exc
    assert user is not None
    return open_session(db, user=user, ip=ip, max_age_s=max_age_s)


def open_session(db: Session, *, user: User, ip: str, max_age_s: int) -> LoginResult:
    """Create a browser session for ``user`` (login, or tests and the demo)."""
    token, csrf = new_token(), new_token()
    now = utcnow()
    expires = now + dt.timedelta(seconds=max_age_s)
    db.execute(delete(WebSession).where(WebSession.user_id == user.id,
                                        WebSession.expires_at <= now))
    db.add(WebSession(token_hash=token_digest(token), user_id=user.id, csrf_token=csrf, ip=ip,
                      expires_at=expires))
    db.flush()
    return LoginResult(user=user, session_token=token, csrf_token=csrf, expires_at=expires)


def logout(db: Session, *, session_token: str) -> None:
    """End the browser session of ``session_token`` (no error if it is gone)."""
    db.execute(delete(WebSession).where(WebSession.token_hash == token_digest(session_token)))


def create_device(db: Session, *, name: str, clinic_id: int) -> tuple[Device, str]:
    """Register a device; returns it and its API token (shown once, stored hashed)."""
    get_clinic(db, clinic_id=clinic_id)
    token = new_token(DEVICE_TOKEN_PREFIX)
    device = Device(name=name, clinic_id=clinic_id, token_hash=token_digest(token))
    db.add(device)
    db.flush()
    return device, token


def get_device(db: Session, *, device_id: int) -> Device:
    """The device or 404."""
    return get_or_404(db, Device, device_id, "device")


def revoke_device(db: Session, *, device_id: int) -> Device:
    """Revoke a device's token: every later request with it gets 401."""
    device = get_device(db, device_id=device_id)
    if device.revoked_at is None:
        device.revoked_at = utcnow()
    db.flush()
    return device


def rotate_device_token(db: Session, *, device_id: int) -> tuple[Device, str]:
    """Issue a new token for a device (the old one stops working); un-revokes it."""
    device = get_device(db, device_id=device_id)
    token = new_token(DEVICE_TOKEN_PREFIX)
    device.token_hash = token_digest(token)
    device.revoked_at = None
    db.flush()
    return device, token


@dataclass(frozen=True)
class SeedResult:
    """What :func:`seed_clinic` created."""

    clinic: Clinic
    admin: User
    clinician: User


def seed_clinic(
    db: Session, *, clinic_name: str, admin_username: str, admin_password: str,
    clinician_username: str, clinician_password: str,
) -> SeedResult:
    """Create a clinic with one admin and one clinician (tests, demo, first start)."""
    clinic = create_clinic(db, name=clinic_name)
    admin = create_user(db, username=admin_username, password=admin_password,
                        role="platform_admin",
                        clinic_id=clinic.id, full_name="Administrator")
    clinician = create_user(db, username=clinician_username, password=clinician_password,
                            role="clinician", clinic_id=clinic.id, full_name="Clinician")
    return SeedResult(clinic=clinic, admin=admin, clinician=clinician)
