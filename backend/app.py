"""The FastAPI application factory and its error handlers."""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable, MutableMapping
from contextlib import asynccontextmanager
from functools import partial
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from sqlalchemy.exc import DataError, IntegrityError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException

from backend import audit, job_queue
from backend.admission import RETRY_AFTER_S, Admission, BatchedReads, LoadShedding, PollReads
from backend.db import make_engine, make_sessionmaker
from backend.errors import DomainError, NotFoundError, validation_detail, validation_errors
from backend.live import make_hub
from backend.notify import NotifyingHub, make_notifier
from backend.routers import (
    admin,
    apidocs,
    auth,
    device,
    exchange,
    health,
    modeling,
    patients,
    runs,
    ui,
)
from backend.routers import sessions as sessions_router
from backend.schemas import Problem
from backend.security import SecurityHeaders
from backend.settings import Settings
from backend.sweeper import RunSweeper

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

MAX_BODY_BYTES = 2 * 1024 * 1024
MAX_IMPORT_BYTES = 32 * 1024 * 1024


class BodyLimit:
    """Reject bodies above a size with 413, before they are parsed (pure ASGI)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = MAX_IMPORT_BYTES if scope["path"].endswith("/import") else MAX_BODY_BYTES
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > limit):
            await _too_large(send, limit)
            return
        received = 0

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise _BodyTooLargeError
            return message

        try:
            await self.app(scope, counting_receive, send)
        except _BodyTooLargeError:
            await _too_large(send, limit)


class _BodyTooLargeError(Exception):
    pass


async def _too_large(send: Send, limit: int) -> None:
    response = JSONResponse({"detail": f"request body larger than {limit} bytes"},
                            status_code=413)
    await send({"type": "http.response.start", "status": 413,
                "headers": [(k.encode(), v.encode()) for k, v in response.headers.items()]})
    await send({"type": "http.response.body", "body": response.body})


def _domain_error(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, DomainError)
    retry = exc.extra.get("retry_after_s")
    return JSONResponse({"detail": exc.detail, **exc.extra}, status_code=exc.status_code,
                        headers=None if retry is None else {"Retry-After": str(retry)})


def _integrity_error(_: Request, exc: Exception) -> JSONResponse:
    reason = str(getattr(exc, "orig", exc)).splitlines()[0][:300]
    return JSONResponse({"detail": f"conflicts with stored data: {reason}"}, status_code=409)


def _data_error(_: Request, exc: Exception) -> JSONResponse:
    reason = str(getattr(exc, "orig", exc)).splitlines()[0][:300]
    return JSONResponse({"detail": f"value not accepted by the database: {reason}"},
                        status_code=422)


def _database_busy(_: Request, exc: Exception) -> JSONResponse:
    """No connection within the pool timeout, or the database refused or broke one (down,
    too many connections, locked, a deadlock): nothing was stored, retrying is safe."""
    reason = str(getattr(exc, "orig", exc)).splitlines()[0][:200]
    return JSONResponse({"detail": f"the database is busy or unavailable ({reason}): nothing "
                                   f"was changed, retry after {RETRY_AFTER_S} s",
                         "retry_after_s": RETRY_AFTER_S},
                        status_code=503, headers={"Retry-After": str(RETRY_AFTER_S)})


JSON_404_PREFIXES = ("/api/", "/static/", "/vendor/", "/healthz", "/readyz", "/openapi.json")
"""Paths whose unknown addresses keep the JSON 404 (API, files, health, schema)."""


async def _http_error(request: Request, exc: Exception) -> Response:
    """Unknown pages get the HTML 404 page; the API (and files) keep the JSON answer."""
    assert isinstance(exc, StarletteHTTPException)
    if exc.status_code == 404 and not request.url.path.startswith(JSON_404_PREFIXES):
        return ui.not_found_page(request)
    return await http_exception_handler(request, exc)


def _validation_error(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    # the default handler echoes the input, which may hold NaN (not JSON): report loc + msg
    errors = validation_errors(exc.errors())
    return JSONResponse({"detail": validation_detail(errors), "errors": errors},
                        status_code=422)


def _openapi(app: FastAPI) -> Callable[[], dict[str, Any]]:
    """The schema with every 422 answer documented as :class:`Problem`."""

    def build() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version,
                             description=app.description, routes=app.routes)
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components["Problem"] = Problem.model_json_schema(ref_template="#/components/schemas/"
                                                          "{model}")
        for name, sub in components["Problem"].pop("$defs", {}).items():
            components.setdefault(name, sub)
        problem = {"description": "Invalid input", "content": {"application/json": {
            "schema": {"$ref": "#/components/schemas/Problem"}}}}
        for operations in schema.get("paths", {}).values():
            for op in operations.values():
                op.setdefault("responses", {})["422"] = problem
        components.pop("HTTPValidationError", None)
        components.pop("ValidationError", None)
        app.openapi_schema = schema
        return schema

    return build


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app: engine, sessions (with the audit hook), live hub, routes."""
    settings = settings or Settings()
    engine = make_engine(settings.database_url, pool_size=settings.db_pool_size,
                         max_overflow=settings.db_max_overflow,
                         pool_timeout=settings.db_pool_timeout_s)
    factory = make_sessionmaker(engine)
    audit.install(factory, settings)
    hub = NotifyingHub(make_hub(settings.redis_url), make_notifier(settings.redis_url))
    job_queue.configure(job_queue.CeleryQueue(settings))

    sweeper = RunSweeper(factory, interval_s=settings.run_sweep_s,
                         lease_s=settings.device_lease_s, stop_grace_s=settings.stop_grace_s,
                         publish=hub.publish)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        if settings.run_sweep_s > 0:
            sweeper.start()
        yield
        sweeper.stop()
        hub.close()
        engine.dispose()

    app = FastAPI(title="NMES-RISE clinical platform", version="0.1.0", lifespan=lifespan,
                  docs_url=None, redoc_url=None, swagger_ui_oauth2_redirect_url=None,
                  description="Closed-loop NMES knee rehabilitation with a tuned RISE "
                              "controller: clinic API and device API (docs/device-api.md).")
    app.state.settings, app.state.engine, app.state.sessionmaker = settings, engine, factory
    app.state.live, app.state.notifier = hub, hub.notifier
    app.state.open_polls = {}  # device id -> long polls open in this process
    app.state.poll_reads = PollReads()
    app.state.stop_reads = BatchedReads(
        partial(device.read_stop_commands, factory), app.state.poll_reads,
        missing=lambda run_id: NotFoundError(f"run {run_id} does not exist"))
    # routes are matched in this order, one by one: the device API (2 chunk PUTs a second per
    # device) right after the health checks; no other router has a path under /api/v1/device
    for module in (health, device, auth, admin, patients, sessions_router, runs, modeling,
                   exchange, ui):
        app.include_router(module.router)
    ui.mount_static(app)
    if settings.serve_api_docs:
        apidocs.install(app)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(DomainError, _domain_error)
    app.add_exception_handler(IntegrityError, _integrity_error)
    app.add_exception_handler(DataError, _data_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(PoolTimeoutError, _database_busy)
    app.add_exception_handler(OperationalError, _database_busy)
    app.openapi = _openapi(app)  # type: ignore[method-assign]
    app.add_middleware(BodyLimit)
    app.add_middleware(LoadShedding, admission=Admission(
        settings.max_requests, settings.request_queue_s,
        max_line=settings.request_line))
    app.add_middleware(SecurityHeaders, hsts=settings.secure_cookies)  # outermost: every answer
    return app
