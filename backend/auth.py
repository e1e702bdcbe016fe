"""One authorization path for every route, browser or device.

:func:`get_principal` resolves who is calling: a browser user by the HttpOnly session cookie
(unsafe methods also need the double-submit CSRF token), a device by ``Authorization: Bearer``,
or nobody. :func:`authorize` is the single permission check; every route calls it, through
:func:`require` (role level, before the body is read) and the resource loaders of
:mod:`backend.deps` (clinic or device scope).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Annotated, Any

from fastapi import Depends, Request
from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from backend import audit
from backend.audit import Actor
from backend.dbdeps import DbSession
from backend.errors import ForbiddenError, UnauthenticatedError
from backend.models import Device, User, WebSession, utcnow
from backend.security import real_client_address, warn_untrusted_forwarder

SESSION_COOKIE = "nmes_session"
CSRF_COOKIE = "nmes_csrf"
CSRF_HEADER = "X-CSRF-Token"
DEVICE_TOKEN_PREFIX = "nmesd_"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
PLATFORM_ADMIN = "platform_admin"
"""Manages every clinic: clinics, platform admins, the audit log; sees every clinic's data."""
CLINIC_ADMIN = "admin"
"""Manages the users and devices of one clinic and sees its patients, no other clinic's."""
ADMIN_ROLES = frozenset({PLATFORM_ADMIN, CLINIC_ADMIN})


def token_digest(token: str) -> str:
    """SHA-256 (hex) under which a session or device token is stored."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def new_token(prefix: str = "") -> str:
    """A fresh random token (256 bits)."""
    return prefix + secrets.token_urlsafe(32)


@dataclass(frozen=True)
class Principal:
    """The caller: a user, a device or anonymous; ``ip`` is the client address."""

    user: User | None = None
    device: Device | None = None
    ip: str = ""

    @property
    def kind(self) -> str:
        """``user``, ``device`` or ``anonymous``."""
        return "user" if self.user else "device" if self.device else "anonymous"

    @property
    def is_admin(self) -> bool:
        """Whether the caller is an admin (of a clinic, or of the platform)."""
        return self.user is not None and self.user.role in ADMIN_ROLES

    @property
    def is_platform_admin(self) -> bool:
        """Whether the caller is a platform admin (every clinic)."""
        return self.user is not None and self.user.role == PLATFORM_ADMIN

    @property
    def clinic_scope(self) -> int | None:
        """The only clinic the caller's lists show; None for a platform admin (all)."""
        if self.is_platform_admin or self.user is None:
            return None
        return self.user.clinic_id

    def actor(self) -> Actor:
        """The audit log's view of the caller."""
        if self.user:
            return Actor("user", self.user.id, self.user.username, self.ip)
        if self.device:
            return Actor("device", self.device.id, self.device.name, self.ip)
        return Actor("anonymous", None, "", self.ip)


def client_ip(request: Request) -> str:
    """The client's address: the socket's peer, or behind a trusted proxy (setting
    ``NMES_TRUSTED_PROXIES``) the address that proxy saw (``X-Forwarded-For``)."""
    peer = request.client.host if request.client else ""
    proxies = request.app.state.settings.trusted_proxies
    forwarded_for = request.headers.getlist("x-forwarded-for")
    warn_untrusted_forwarder(peer, forwarded_for, proxies)
    return real_client_address(peer, forwarded_for, proxies)


_DEVICE_BY_TOKEN = select(Device).where(Device.token_hash == bindparam("token_hash"))
"""Built once (every device request runs it): its SQL and cache key are computed once."""


def _device_from_bearer(db: Session, header: str) -> Device:
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise UnauthenticatedError("Authorization header must be 'Bearer <device token>'")
    device = db.scalar(_DEVICE_BY_TOKEN, {"token_hash": token_digest(token.strip())})
    if device is None or device.revoked_at is not None:
        raise UnauthenticatedError("unknown or revoked device token")
    return device


def _user_from_cookie(db: Session, request: Request, cookie: str) -> User | None:
    ws = db.get(WebSession, token_digest(cookie))
    if ws is None or ws.expires_at <= utcnow():
        return None
    user = db.get(User, ws.user_id)
    if user is None or not user.is_active:
        return None
    if request.method not in SAFE_METHODS:
        header = request.headers.get(CSRF_HEADER, "")
        cookie_csrf = request.cookies.get(CSRF_COOKIE, "")
        if not (header and hmac.compare_digest(header, ws.csrf_token)
                and hmac.compare_digest(cookie_csrf, ws.csrf_token)):
            raise ForbiddenError(f"CSRF check failed: send the {CSRF_COOKIE} cookie's value in the "
                                 f"{CSRF_HEADER} header")
    return user


def audit_denial(db: Session, request: Request, actor: Actor, reason: str) -> None:
    """Log a refused request (403) in its own transaction: the request's is rolled back."""
    audit.record_now(db, actor=actor, action="denied", resource="route",
                     detail={"route": f"{request.method} {request.url.path}", "reason": reason})


def get_principal(request: Request, db: DbSession) -> Principal:
    """Resolve the caller of ``request`` (see the module docstring)."""
    ip = client_ip(request)
    header = request.headers.get("authorization")
    if header:
        return Principal(device=_device_from_bearer(db, header), ip=ip)
    cookie = request.cookies.get(SESSION_COOKIE)
    if cookie:
        try:
            user = _user_from_cookie(db, request, cookie)
        except ForbiddenError as exc:  # a CSRF failure
            audit_denial(db, request, Actor("anonymous", None, "", ip), exc.detail)
            raise
        if user is not None:
            return Principal(user=user, ip=ip)
    return Principal(ip=ip)


CurrentPrincipal = Annotated[Principal, Depends(get_principal)]


class Perm(StrEnum):
    """What a route needs."""

    PLATFORM = "platform"
    """a platform admin"""
    ADMIN = "admin"
    """an admin: a platform admin, or a clinic admin for a resource of their clinic"""
    USER = "user"
    """any logged-in user"""
    CLINIC = "clinic"
    """a user of the resource's clinic, or a platform admin"""
    DEVICE = "device"
    """a device, for its own runs only"""
    ANY = "any"
    """any authenticated caller, user or device"""


class _Unscoped:
    """Marker: the check is at role level, no particular resource."""


UNSCOPED = _Unscoped()


def authorize(
    principal: Principal, perm: Perm, *, clinic_id: int | _Unscoped = UNSCOPED,
    device_id: int | _Unscoped | None = UNSCOPED, what: str = "this resource",
) -> None:
    """The permission check of every route; raises 401 or 403 with the reason.

    ``clinic_id`` / ``device_id`` scope the check to a resource of that clinic or device; a
    resource without a device (``device_id=None``, e.g. an imported run) belongs to no device.
    """
    if principal.kind == "anonymous":
        raise UnauthenticatedError("log in (session cookie) or send a device token")
    if perm is Perm.ANY:
        return
    if perm is Perm.DEVICE:
        if principal.device is None:
            raise ForbiddenError("only a device (bridge) may call this")
        if not isinstance(device_id, _Unscoped) and device_id != principal.device.id:
            raise ForbiddenError(f"{what} is not planned for this device")
        return
    user = principal.user
    if user is None:
        raise ForbiddenError("a device may only use the device API")
    if perm is Perm.PLATFORM and user.role != PLATFORM_ADMIN:
        raise ForbiddenError("only a platform admin may do this")
    if perm is Perm.ADMIN and user.role not in ADMIN_ROLES:
        raise ForbiddenError("only an admin may do this")
    if perm in (Perm.CLINIC, Perm.ADMIN) and user.role != PLATFORM_ADMIN \
            and not isinstance(clinic_id, _Unscoped) and clinic_id != user.clinic_id:
        raise ForbiddenError(f"{what} belongs to another clinic")


def authorize_audited(db: Session, request: Request, principal: Principal, perm: Perm,
                      **scope: Any) -> None:
    """:func:`authorize`, logging a refusal (403) as ``denied``."""
    try:
        authorize(principal, perm, **scope)
    except ForbiddenError as exc:
        audit_denial(db, request, principal.actor(), exc.detail)
        raise


def require(perm: Perm) -> Callable[..., Awaitable[Principal]]:
    """A dependency that checks ``perm`` at role level before the request body is read."""

    async def dependency(principal: CurrentPrincipal, request: Request,
                         db: DbSession) -> Principal:
        # on the event loop (no thread hop): only a refusal touches the database
        try:
            authorize(principal, perm)
        except ForbiddenError as exc:
            await run_in_threadpool(audit_denial, db, request, principal.actor(), exc.detail)
            raise
        return principal

    dependency.__name__ = f"require_{perm.value}"
    return dependency


PlatformPrincipal = Annotated[Principal, Depends(require(Perm.PLATFORM))]
AdminPrincipal = Annotated[Principal, Depends(require(Perm.ADMIN))]
UserPrincipal = Annotated[Principal, Depends(require(Perm.USER))]
DevicePrincipal = Annotated[Principal, Depends(require(Perm.DEVICE))]
AnyPrincipal = Annotated[Principal, Depends(require(Perm.ANY))]
