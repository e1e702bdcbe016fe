"""Admin: clinics, users, devices, audit log.

A platform admin manages every clinic; a clinic admin the users and devices of their own clinic
only (lists show that clinic, a resource of another one is refused and the refusal audited).
Clinics, platform admins and the audit log are the platform admin's.
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from backend import audit
from backend.auth import (
    PLATFORM_ADMIN,
    AdminPrincipal,
    Perm,
    PlatformPrincipal,
    Principal,
    authorize_audited,
)
from backend.dbdeps import DbSession
from backend.deps import AuditRequestDep, audit_event
from backend.models import AuditEntry, Clinic, Device, User
from backend.schemas import (
    AuditEntryOut,
    AuditVerifyOut,
    ClinicIn,
    ClinicOut,
    ClinicPatch,
    DeviceIn,
    DeviceOut,
    DeviceWithToken,
    PathId,
    UserIn,
    UserOut,
    UserPatch,
)
from backend.services import accounts, audit_log

router = APIRouter(prefix="/api/v1", tags=["admin"])


@router.get("/clinics", response_model=list[ClinicOut])
def list_clinics(principal: AdminPrincipal, db: DbSession) -> list[Clinic]:
    """Every clinic (a clinic admin: their own)."""
    return accounts.list_clinics(db, clinic_id=principal.clinic_scope)


@router.post("/clinics", response_model=ClinicOut, status_code=201)
def create_clinic(body: ClinicIn, principal: PlatformPrincipal, db: DbSession) -> Clinic:
    """Add a clinic (platform admins)."""
    clinic = accounts.create_clinic(db, name=body.name, timezone=body.timezone,
                                    rest_between_runs_s=body.rest_between_runs_s)
    audit_event(db, principal, "create", "clinic", clinic.id, name=clinic.name,
                timezone=clinic.timezone, rest_between_runs_s=clinic.rest_between_runs_s)
    return clinic


@router.patch("/clinics/{clinic_id}", response_model=ClinicOut)
def update_clinic(clinic_id: PathId, body: ClinicPatch, principal: AdminPrincipal,
                  request: Request, db: DbSession) -> Clinic:
    """Change a clinic's settings: its time zone, its rest between runs (its admins and
    platform admins; each change audited with the old and the new value)."""
    authorize_audited(db, request, principal, Perm.ADMIN, clinic_id=clinic_id,
                      what=f"clinic {clinic_id}")
    before = accounts.get_clinic(db, clinic_id=clinic_id)
    old = {"timezone": before.timezone, "rest_between_runs_s": before.rest_between_runs_s}
    changes = body.model_dump(exclude_none=True)
    clinic = accounts.update_clinic(db, clinic_id=clinic_id, **changes)
    audit_event(db, principal, "update", "clinic", clinic.id, name=clinic.name,
                **{k: {"old": old[k], "new": v} for k, v in changes.items()})
    return clinic


@router.get("/users", response_model=list[UserOut])
def list_users(principal: AdminPrincipal, db: DbSession) -> list[User]:
    """Every user (a clinic admin: their clinic's)."""
    return accounts.list_users(db, clinic_id=principal.clinic_scope)


def _check_role_grant(db: DbSession, request: Request, principal: Principal,
                      roles: set[str | None]) -> None:
    if PLATFORM_ADMIN in roles:
        authorize_audited(db, request, principal, Perm.PLATFORM)


@router.post("/users", response_model=UserOut, status_code=201)
def create_user(body: UserIn, principal: AdminPrincipal, request: Request,
                db: DbSession) -> User:
    """Add a user (Argon2-hashed password) to a clinic the caller manages."""
    authorize_audited(db, request, principal, Perm.ADMIN, clinic_id=body.clinic_id,
                      what=f"clinic {body.clinic_id}")
    _check_role_grant(db, request, principal, {body.role})
    user = accounts.create_user(db, username=body.username, password=body.password,
                                role=body.role, clinic_id=body.clinic_id,
                                full_name=body.full_name)
    audit_event(db, principal, "create", "user", user.id, username=user.username,
                role=user.role, clinic_id=user.clinic_id)
    return user


@router.patch("/users/{user_id}", response_model=UserOut)
def update_user(user_id: PathId, body: UserPatch, principal: AdminPrincipal, request: Request,
                db: DbSession) -> User:
    """Change a user's password, role, name or active flag (each change audited)."""
    changes = body.model_dump(exclude_unset=True)
    before = accounts.get_user(db, user_id=user_id)
    authorize_audited(db, request, principal, Perm.ADMIN, clinic_id=before.clinic_id,
                      what=f"user {user_id}")
    _check_role_grant(db, request, principal, {before.role, changes.get("role")})
    old_role, was_active = before.role, before.is_active
    user = accounts.update_user(db, user_id=user_id, **changes)
    if changes.get("role") is not None and changes["role"] != old_role:
        audit_event(db, principal, "role_change", "user", user.id, username=user.username,
                    old=old_role, new=user.role)
    if changes.get("password") is not None:
        audit_event(db, principal, "password_reset", "user", user.id, username=user.username)
    if changes.get("is_active") is not None and changes["is_active"] != was_active:
        audit_event(db, principal, "activate" if user.is_active else "deactivate", "user",
                    user.id, username=user.username)
    if changes.get("full_name") is not None:
        audit_event(db, principal, "update", "user", user.id, username=user.username,
                    fields=["full_name"])
    return user


@router.get("/devices", response_model=list[DeviceOut])
def list_devices(principal: AdminPrincipal, db: DbSession) -> list[Device]:
    """Every device (a clinic admin: their clinic's)."""
    return accounts.list_devices(db, clinic_id=principal.clinic_scope)


@router.post("/devices", response_model=DeviceWithToken, status_code=201)
def create_device(body: DeviceIn, principal: AdminPrincipal, request: Request,
                  db: DbSession) -> DeviceWithToken:
    """Register a device; the answer carries its API token, shown only this once."""
    authorize_audited(db, request, principal, Perm.ADMIN, clinic_id=body.clinic_id,
                      what=f"clinic {body.clinic_id}")
    device, token = accounts.create_device(db, name=body.name, clinic_id=body.clinic_id)
    audit_event(db, principal, "create", "device", device.id, name=device.name,
                clinic_id=device.clinic_id)
    return DeviceWithToken(**DeviceOut.model_validate(device).model_dump(), token=token)


def _managed_device(db: DbSession, request: Request, principal: Principal,
                    device_id: int) -> Device:
    device = accounts.get_device(db, device_id=device_id)
    authorize_audited(db, request, principal, Perm.ADMIN, clinic_id=device.clinic_id,
                      what=f"device {device_id}")
    return device


@router.post("/devices/{device_id}/revoke", response_model=DeviceOut)
def revoke_device(device_id: PathId, principal: AdminPrincipal, request: Request,
                  db: DbSession) -> Device:
    """Revoke a device's token."""
    _managed_device(db, request, principal, device_id)
    device = accounts.revoke_device(db, device_id=device_id)
    audit_event(db, principal, "revoke", "device", device.id, name=device.name)
    return device


@router.post("/devices/{device_id}/token", response_model=DeviceWithToken)
def rotate_device_token(device_id: PathId, principal: AdminPrincipal, request: Request,
                        db: DbSession) -> DeviceWithToken:
    """Issue a new token for a device (the old one stops working)."""
    _managed_device(db, request, principal, device_id)
    device, token = accounts.rotate_device_token(db, device_id=device_id)
    audit_event(db, principal, "rotate_token", "device", device.id, name=device.name)
    return DeviceWithToken(**DeviceOut.model_validate(device).model_dump(), token=token)


@router.get("/audit", response_model=list[AuditEntryOut])
def list_audit(principal: PlatformPrincipal, db: DbSession, query: AuditRequestDep,
               response: Response) -> list[AuditEntry]:
    """Audit entries, newest first, filtered (actor, action, resource, patient, days) and paged
    by id: ``before_id`` = older than that entry, ``after_id`` = newer. The cursors of the
    older and the newer page are in the ``X-Audit-Older-Before-Id`` / ``X-Audit-Newer-After-Id``
    headers (absent when there is no such page); platform admins."""
    page = audit_log.audit_page(db, query.filter, limit=query.limit,
                                before_id=query.before_id, after_id=query.after_id)
    if page.older_before_id is not None:
        response.headers["X-Audit-Older-Before-Id"] = str(page.older_before_id)
    if page.newer_after_id is not None:
        response.headers["X-Audit-Newer-After-Id"] = str(page.newer_after_id)
    return page.entries


@router.get("/audit/verify", response_model=AuditVerifyOut)
def verify_audit(principal: PlatformPrincipal, db: DbSession) -> AuditVerifyOut:
    """Check the keyed chain and its checkpoints: ok, or the first broken entry and why."""
    return AuditVerifyOut(**audit.verify_chain(db))
