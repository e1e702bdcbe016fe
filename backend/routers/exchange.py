"""Import of past recordings, export of a patient (zip, FHIR)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response

from backend.auth import UserPrincipal
from backend.dbdeps import DbSession
from backend.deps import PatientDep, audit_access
from backend.models import Run
from backend.schemas import ImportIn, Message, RunOut
from backend.services import exchange

router = APIRouter(prefix="/api/v1/patients", tags=["import-export"])


@router.post("/{patient_id}/import", response_model=RunOut, status_code=201,
             responses={422: {"model": Message}})
def import_recording(body: ImportIn, patient: PatientDep, principal: UserPrincipal,
                     db: DbSession) -> Run:
    """Import a past recording (CSV of SPEC section 9) as a run of kind ``imported``."""
    assert principal.user is not None
    run = exchange.import_recording(db, patient=patient, csv_text=body.csv, name=body.name,
                                    role=body.role, reference=body.reference,
                                    session_id=body.session_id, created_by_id=principal.user.id)
    audit_access(db, principal, "import", "run", run.id, patient.id, n=run.n_samples)
    return run


@router.get("/{patient_id}/export.zip", response_class=Response,
            responses={200: {"content": {"application/zip": {}}}})
def export_zip(patient: PatientDep, principal: UserPrincipal, db: DbSession) -> Response:
    """The patient as a zip: patient.json and one CSV per recorded run."""
    data = exchange.export_zip(db, patient=patient)
    audit_access(db, principal, "export", "patient", patient.id, patient.id, format="zip")
    return Response(content=data, media_type="application/zip", headers={
        "Content-Disposition": f'attachment; filename="patient-{patient.code}.zip"'})


@router.get("/{patient_id}/export/fhir", response_model=dict[str, Any])
def export_fhir(patient: PatientDep, principal: UserPrincipal, db: DbSession) -> dict[str, Any]:
    """The patient as a FHIR R4 bundle (Patient, Device, Observation with SampledData)."""
    bundle = exchange.export_fhir(db, patient=patient)
    audit_access(db, principal, "export", "patient", patient.id, patient.id, format="fhir")
    return bundle
