"""Domain errors raised by services; the app turns them into JSON 4xx answers."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


class DomainError(Exception):
    """Base class: an HTTP status and a message saying what is wrong."""

    status_code = 400

    def __init__(self, detail: str, **extra: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        self.extra = extra


class NotFoundError(DomainError):
    """The named object does not exist."""

    status_code = 404


class ConflictError(DomainError):
    """The request contradicts the stored state (wrong step, duplicate, different content)."""

    status_code = 409


class InvalidError(DomainError):
    """The request's content is invalid (the message names the field)."""

    status_code = 422


class UnauthenticatedError(DomainError):
    """No valid credentials."""

    status_code = 401


class ForbiddenError(DomainError):
    """Valid credentials, but not allowed."""

    status_code = 403


class ThrottledError(DomainError):
    """Too many attempts (``retry_after_s`` in ``extra`` becomes the ``Retry-After``)."""

    status_code = 429


class BusyError(DomainError):
    """Not now, nothing changed: retry after ``retry_after_s`` (in ``extra``) seconds."""

    status_code = 503


def validation_errors(errors: Sequence[Any]) -> list[dict[str, Any]]:
    """Pydantic's errors as ``{loc, msg, type}`` (never the input: it may hold NaN or data)."""
    return [{"loc": [p if isinstance(p, int) else str(p) for p in e.get("loc", ())],
             "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))} for e in errors]


def validation_detail(errors: list[dict[str, Any]]) -> str:
    """One line naming each wrong field: ``query.q: String should have at most 100 ...``."""
    return "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors) \
        or "invalid request"
