"""Resource loaders used as route dependencies: load, then authorize (clinic or device scope).

They run before the request body is validated, so an unauthorised caller gets 401/403 whatever
it sends.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Query, Request
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from backend import audit
from backend.auth import (
    DevicePrincipal,
    Perm,
    Principal,
    UserPrincipal,
    authorize,
    authorize_audited,
    get_principal,
)
from backend.dbdeps import DbSession
from backend.errors import ForbiddenError, InvalidError
from backend.models import Job, ModelVersion, Patient, Run, TherapySession, TuningRecord
from backend.schemas import PathId
from backend.services import audit_log, modeling, patients, runs, sessions


def audit_access(db: Session, principal: Principal, action: str, resource: str,
                 resource_id: object, patient_id: int | None, **detail: object) -> None:
    """Queue an audit entry for an access to patient data."""
    audit.record(db, actor=principal.actor(), action=action, resource=resource,
                 resource_id=resource_id, patient_id=patient_id,
                 detail={k: v for k, v in detail.items() if v is not None})


def audit_event(db: Session, principal: Principal, action: str, resource: str,
                resource_id: object, **detail: object) -> None:
    """Queue an audit entry for a security event that concerns no patient (accounts,
    devices, clinics)."""
    audit_access(db, principal, action, resource, resource_id, None, **detail)


def _clinic_check(db: Session, principal: Principal, patient_id: int, what: str) -> Patient:
    patient = patients.get_patient(db, patient_id=patient_id)
    try:
        authorize(principal, Perm.CLINIC, clinic_id=patient.clinic_id, what=what)
    except ForbiddenError:
        # a refused attempt on a patient's data is kept, although the request is rolled back
        audit.record_now(db, actor=principal.actor(), action="denied", resource="patient",
                         resource_id=patient_id, patient_id=patient_id, detail={"what": what})
        raise
    return patient


def load_patient(patient_id: PathId, principal: UserPrincipal, db: DbSession) -> Patient:
    """The patient of the path, if the user may see it."""
    return _clinic_check(db, principal, patient_id, f"patient {patient_id}")


def load_session(session_id: PathId, principal: UserPrincipal, db: DbSession) -> TherapySession:
    """The session of the path, if the user may see its patient."""
    session = sessions.get_session(db, session_id=session_id)
    _clinic_check(db, principal, session.patient_id, f"session {session_id}")
    return session


def load_run(run_id: PathId, principal: UserPrincipal, db: DbSession) -> Run:
    """The run of the path, if the user may see its patient."""
    run = runs.get_run(db, run_id=run_id)
    _clinic_check(db, principal, run.patient_id, f"run {run_id}")
    return run


def load_device_run(run_id: PathId, principal: DevicePrincipal, db: DbSession) -> Run:
    """The run of the path, if it is planned for the calling device (the services that write
    it take its lock themselves, after the body is validated: :func:`runs.lock_run`)."""
    run = runs.get_run(db, run_id=run_id)
    authorize(principal, Perm.DEVICE, device_id=run.device_id, what=f"run {run_id}")
    return run


@dataclass(frozen=True)
class DeviceRunCall:
    """The calling device and the run of the path, checked as :data:`DevicePrincipal` and
    :data:`DeviceRunDep` check them; of the run only what is needed before its lock."""

    principal: Principal
    run_id: int
    pw_upper_us: float


def _device_run_call(request: Request, db: Session, run_id: int) -> DeviceRunCall:
    principal = get_principal(request, db)
    authorize_audited(db, request, principal, Perm.DEVICE)
    device_id, pw_upper_us = runs.device_scope(db, run_id=run_id)
    authorize(principal, Perm.DEVICE, device_id=device_id, what=f"run {run_id}")
    return DeviceRunCall(principal, run_id, pw_upper_us)


async def load_device_run_call(run_id: PathId, request: Request, db: DbSession) -> DeviceRunCall:
    """The caller (:func:`backend.auth.get_principal`), its role check (``require(DEVICE)``)
    and the run's device (as :func:`load_device_run`), in that order, in one thread hop.

    For the hottest route (the chunk PUT, 2 a second per device): each sync dependency is a
    hop to the thread pool and back, and an ORM read of the whole run (read again under its
    lock anyway) cost the API worker more CPU than the checks themselves.
    """
    return await run_in_threadpool(_device_run_call, request, db, run_id)


def load_model(model_id: PathId, principal: UserPrincipal, db: DbSession) -> ModelVersion:
    """The model version of the path, if the user may see its patient."""
    mv = modeling.get_model_version(db, model_id=model_id)
    _clinic_check(db, principal, mv.patient_id, f"model {model_id}")
    return mv


def load_tuning(tuning_id: PathId, principal: UserPrincipal, db: DbSession) -> TuningRecord:
    """The tuning result of the path, if the user may see its patient."""
    tr = modeling.get_tuning_result(db, tuning_id=tuning_id)
    _clinic_check(db, principal, tr.patient_id, f"tuning result {tuning_id}")
    return tr


def load_job(job_id: PathId, principal: UserPrincipal, db: DbSession) -> Job:
    """The job of the path, if the user may see its patient."""
    job = modeling.get_job(db, job_id=job_id)
    if job.patient_id is None:
        authorize(principal, Perm.ADMIN)
    else:
        _clinic_check(db, principal, job.patient_id, f"job {job_id}")
    return job


PatientDep = Annotated[Patient, Depends(load_patient)]
TherapySessionDep = Annotated[TherapySession, Depends(load_session)]
RunDep = Annotated[Run, Depends(load_run)]
DeviceRunDep = Annotated[Run, Depends(load_device_run)]
DeviceRunCallDep = Annotated[DeviceRunCall, Depends(load_device_run_call)]
ModelDep = Annotated[ModelVersion, Depends(load_model)]
TuningDep = Annotated[TuningRecord, Depends(load_tuning)]
JobDep = Annotated[Job, Depends(load_job)]


@dataclass(frozen=True)
class AuditRequest:
    """What an admin asks of the audit log: a filter and a page (``audit_log.audit_page``)."""

    filter: audit_log.AuditFilter
    limit: int
    before_id: int | None
    after_id: int | None


def _optional_date(name: str, value: str | None) -> dt.date | None:
    if not value:
        return None
    try:
        return dt.date.fromisoformat(value)
    except ValueError:
        raise InvalidError(f"query.{name}: {value!r} is not a day YYYY-MM-DD") from None


def audit_request(
    actor: Annotated[str | None, Query(max_length=audit_log.ACTOR_MAX_CHARS,
                                       description="part of the actor's name, any case")] = None,
    action: Annotated[str | None, Query(pattern=audit_log.ACTION_PATTERN)] = None,
    resource: Annotated[str | None, Query(pattern=audit_log.RESOURCE_PATTERN)] = None,
    patient_id: Annotated[str | None, Query(pattern=r"^[0-9]{0,10}$",
                                            description="a patient id (digits)")] = None,
    since: Annotated[str | None, Query(max_length=10,
                                       description="first day (UTC), YYYY-MM-DD")] = None,
    until: Annotated[str | None, Query(max_length=10,
                                       description="last day (UTC), YYYY-MM-DD")] = None,
    limit: Annotated[int, Query(ge=1, le=audit_log.PAGE_MAX)] = audit_log.PAGE_DEFAULT,
    before_id: Annotated[int | None, Query(ge=1, le=2**62)] = None,
    after_id: Annotated[int | None, Query(ge=0, le=2**62)] = None,
) -> AuditRequest:
    """The audit log's query parameters, checked: 422 naming the bad one, also for an empty
    date range or both cursors. An empty field (a filter form sent as it is) means no filter."""
    if before_id is not None and after_id is not None:
        raise InvalidError("give before_id or after_id, not both")
    patient = int(patient_id) if patient_id else None
    if patient is not None and not 1 <= patient <= 2_147_483_647:
        raise InvalidError(f"query.patient_id: {patient_id} is not a patient id (>= 1)")
    return AuditRequest(
        filter=audit_log.AuditFilter(actor=(actor or "").strip() or None, action=action or None,
                                     resource=resource or None, patient_id=patient,
                                     since=_optional_date("since", since),
                                     until=_optional_date("until", until)),
        limit=limit, before_id=before_id, after_id=after_id)


AuditRequestDep = Annotated[AuditRequest, Depends(audit_request)]
