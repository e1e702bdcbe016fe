"""The per-request database session dependency."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from backend.db import session_scope


def get_db(request: Request) -> Iterator[Session]:
    """A session per request, committed when the route returns (before the answer is sent)."""
    with session_scope(request.app.state.sessionmaker) as db:
        yield db


DbSession = Annotated[Session, Depends(get_db, scope="function")]
