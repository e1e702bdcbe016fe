"""Conversions of ORM objects to response bodies that need more than their columns."""

from __future__ import annotations

from sqlalchemy.orm import Session

from backend.models import ModelVersion, TherapySession
from backend.schemas import ModelOut, SessionOut
from backend.services import modeling
from backend.services.sessions import NEXT_ACTION


def session_out(s: TherapySession) -> SessionOut:
    """A session with the action that comes next."""
    return SessionOut.model_validate(
        {**{c: getattr(s, c) for c in SessionOut.model_fields if hasattr(s, c)},
         "next_action": NEXT_ACTION[s.state].format(id=s.id)})


def model_out(db: Session, mv: ModelVersion) -> ModelOut:
    """A model version with its lineage and weights size (not the weights)."""
    fields = {c: getattr(mv, c) for c in ModelOut.model_fields if hasattr(mv, c)}
    return ModelOut.model_validate({**fields, "weights_bytes": len(mv.weights),
                                    "run_ids": modeling.model_lineage(db, model_id=mv.id)})
