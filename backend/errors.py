"""Domain errors raised by services; the app turns them into JSON 4xx answers."""

from __future__ import annotations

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
    """Too many attempts."""

    status_code = 429
