"""Model versions and jobs."""

from __future__ import annotations

from fastapi import APIRouter, Response

from backend.auth import UserPrincipal
from backend.dbdeps import DbSession
from backend.deps import JobDep, ModelDep, audit_access
from backend.models import Job
from backend.routers.views import model_out
from backend.schemas import JobOut, Message, ModelOut
from backend.services import modeling

router = APIRouter(prefix="/api/v1", tags=["models"])


@router.get("/models/{model_id}", response_model=ModelOut)
def get_model(model: ModelDep, principal: UserPrincipal, db: DbSession) -> ModelOut:
    """A model version: metrics and lineage."""
    audit_access(db, principal, "read", "model", model.id, model.patient_id)
    return model_out(db, model)


@router.get("/models/{model_id}/weights", response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}}}})
def get_weights(model: ModelDep, principal: UserPrincipal, db: DbSession) -> Response:
    """The serialised weights (opaque bytes of ``TrainedModel.to_bytes``)."""
    audit_access(db, principal, "export", "model_weights", model.id, model.patient_id)
    return Response(content=model.weights, media_type="application/octet-stream",
                    headers={"Content-Disposition":
                             f'attachment; filename="model-{model.id}-v{model.version}.bin"',
                             "X-Weights-SHA256": model.weights_sha256})


@router.get("/jobs/{job_id}", response_model=JobOut)
def get_job(job: JobDep, principal: UserPrincipal, db: DbSession) -> Job:
    """A job: state, progress, result."""
    audit_access(db, principal, "read", "job", job.id, job.patient_id)
    return job


@router.post("/jobs/{job_id}/cancel", response_model=JobOut, responses={409: {"model": Message}})
def cancel_job(job: JobDep, principal: UserPrincipal, db: DbSession) -> Job:
    """Cancel a job (a running one stops at its next progress check)."""
    job = modeling.cancel_job(db, job=job)
    audit_access(db, principal, "update", "job", job.id, job.patient_id, step="cancel")
    return job
