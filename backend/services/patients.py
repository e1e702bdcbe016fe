"""Patients of a clinic: pseudonymous code, condition and clinical description."""

from __future__ import annotations

from typing import Any

from sqlalchemy import exists, func, select
from sqlalchemy.orm import Session

from backend.db import get_or_404
from backend.errors import ConflictError
from backend.models import Patient, Run, TherapySession
from backend.services.accounts import get_clinic

PATIENT_FIELDS = ("code", "condition", "birth_year", "sex", "injury_level", "injury_date",
                  "ais_grade", "notes")


def create_patient(db: Session, *, clinic_id: int, fields: dict[str, Any]) -> Patient:
    """Add a patient to a clinic; 409 if the code is taken in that clinic."""
    get_clinic(db, clinic_id=clinic_id)
    _check_code_free(db, clinic_id=clinic_id, code=fields["code"])
    patient = Patient(clinic_id=clinic_id, **{k: v for k, v in fields.items()
                                              if k in PATIENT_FIELDS})
    db.add(patient)
    db.flush()
    return patient


def _check_code_free(db: Session, *, clinic_id: int, code: str, except_id: int = 0) -> None:
    taken = db.scalar(select(Patient.id).where(Patient.clinic_id == clinic_id,
                                               Patient.code == code, Patient.id != except_id))
    if taken:
        raise ConflictError(f"patient code {code!r} is already used in this clinic")


def get_patient(db: Session, *, patient_id: int) -> Patient:
    """The patient or 404."""
    return get_or_404(db, Patient, patient_id, "patient")


def update_patient(db: Session, *, patient: Patient, fields: dict[str, Any]) -> Patient:
    """Change the given fields of a patient."""
    if "code" in fields and fields["code"] != patient.code:
        _check_code_free(db, clinic_id=patient.clinic_id, code=fields["code"],
                         except_id=patient.id)
    for key, value in fields.items():
        if key in PATIENT_FIELDS:
            setattr(patient, key, value)
    db.flush()
    return patient


def delete_patient(db: Session, *, patient: Patient) -> None:
    """Delete a patient without recorded data; 409 once sessions or runs exist."""
    has_data = db.scalar(select(exists().where(TherapySession.patient_id == patient.id))) or \
        db.scalar(select(exists().where(Run.patient_id == patient.id)))
    if has_data:
        raise ConflictError(f"patient {patient.code} has sessions or recordings: clinical data are "
                            "kept, the patient cannot be deleted")
    db.delete(patient)
    db.flush()


def search_patients(
    db: Session, *, clinic_id: int | None, query: str | None = None, condition: str | None = None,
    limit: int = 100, offset: int = 0,
) -> tuple[list[Patient], int]:
    """Patients of one clinic (or all with ``clinic_id=None``) whose code contains ``query``."""
    stmt = select(Patient)
    if clinic_id is not None:
        stmt = stmt.where(Patient.clinic_id == clinic_id)
    if query:
        escaped = query.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
        stmt = stmt.where(func.lower(Patient.code).like(f"%{escaped.lower()}%", escape="\\"))
    if condition:
        stmt = stmt.where(Patient.condition == condition)
    total = db.scalar(select(func.count()).select_from(stmt.subquery())) or 0
    rows = db.scalars(stmt.order_by(Patient.code, Patient.id).limit(limit).offset(offset)).all()
    return list(rows), int(total)
