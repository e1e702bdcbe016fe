"""The clinician UI: server-rendered HTML pages (Jinja2) over the same services as the JSON API.

Pages only read; every change goes through the JSON API (``/api/v1``) from small ES modules,
so there is one authorization path and one audit trail. The pages use the API's resource
loaders (clinic scope) and render errors as HTML: 401 shows the login form in place (the URL
stays, the page reloads after login), 403/404/409 say what is wrong in words.

The session wizard has one page per step of SPEC section 2; a page for a step the session is
not at redirects (303) to the page of the step it is at.
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Annotated, Any
from zoneinfo import ZoneInfo

import plotly
from fastapi import APIRouter, FastAPI, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from jinja2 import pass_context
from jinja2.runtime import Context
from markupsafe import Markup
from sqlalchemy.orm import object_session

from backend.auth import (
    AdminPrincipal,
    CurrentPrincipal,
    PlatformPrincipal,
    Principal,
    UserPrincipal,
)
from backend.dbdeps import DbSession
from backend.deps import AuditRequestDep, PatientDep, TherapySessionDep, audit_access
from backend.errors import DomainError, validation_detail, validation_errors
from backend.models import DEFAULT_TIMEZONE
from backend.security import safe_redirect_path
from backend.services import accounts, history, pages, report
from backend.services.pages import STEP_PAGES

FRONTEND = Path(__file__).resolve().parents[2] / "frontend"
PLOTLY_DIR = Path(plotly.__file__).resolve().parent / "package_data"
templates = Jinja2Templates(directory=str(FRONTEND / "templates"))
AXES = {"time": "time (s)", "angle": "knee angle (deg)", "pw": "pulse width (µs)",
        "angle_reached": "angle reached (deg)", "rmse": "RMSE (deg)", "session": "session"}

def _error_page(request: Request, status: int, detail: str) -> Response:
    if status == 401:
        here = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        return templates.TemplateResponse(request, "login.html",
                                          {"user": None, "next": safe_redirect_path(here),
                                           "detail": detail}, status_code=401)
    titles = {403: "Not allowed", 404: "Not found", 409: "Not possible now",
              422: "Not understood"}
    return templates.TemplateResponse(request, "error.html",
                                      {"user": None, "status": status, "detail": detail,
                                       "title": titles.get(status, "Error")},
                                      status_code=status)


def not_found_page(request: Request) -> Response:
    """The HTML 404 page of a path that no route serves (outside the API)."""
    return _error_page(request, 404, f"no page at {request.url.path}")


class PageRoute(APIRoute):
    """A route whose domain and validation errors are answered as HTML pages."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def page_handler(request: Request) -> Response:
            try:
                return await handler(request)
            except DomainError as exc:
                return _error_page(request, exc.status_code, exc.detail)
            except RequestValidationError as exc:
                errors = validation_errors(exc.errors())
                if all(e["loc"][:1] == ["path"] for e in errors):  # /patients/abc: no such page
                    return not_found_page(request)
                return _error_page(request, 422, validation_detail(errors))

        return page_handler


router = APIRouter(tags=["ui"], route_class=PageRoute, include_in_schema=False)


def mount_static(app: FastAPI) -> None:
    """Serve the UI's static files and plotly.js from the installed plotly package (no CDN)."""
    app.mount("/static", StaticFiles(directory=str(FRONTEND / "static")), name="static")
    app.mount("/vendor/plotly", StaticFiles(directory=str(PLOTLY_DIR)), name="plotly")


def _page(request: Request, name: str, principal: Principal, **context: Any) -> Response:
    user = principal.user
    db = object_session(user) if user is not None else None
    tz = (accounts.clinic_timezone(db, clinic_id=user.clinic_id)
          if user is not None and db is not None else DEFAULT_TIMEZONE)
    return templates.TemplateResponse(request, name, {"user": user, "axes": AXES,
                                                      "clinic_tz": tz, **context})


@pass_context
def _clinic_time(ctx: Context, value: dt.datetime | None, fmt: str = "%Y-%m-%d %H:%M") -> str:
    """A stored (UTC) time in the time zone of the user's clinic, with the zone's name."""
    if value is None:
        return ""
    local = value.astimezone(ZoneInfo(ctx.get("clinic_tz") or DEFAULT_TIMEZONE))
    return f"{local.strftime(fmt)} {local.tzname()}"


def _json(value: Any) -> Markup:
    """JSON for a ``<script type=application/json>`` block (no ``</`` or ``<!--`` inside)."""
    text = json.dumps(value, default=str, separators=(",", ":"))
    return Markup(text.replace("<", "\\u003c"))


templates.env.filters["tojson_script"] = _json
templates.env.filters["clinic_time"] = _clinic_time
templates.env.filters["num"] = lambda v, nd=2: "NC" if v is None else f"{float(v):.{nd}f}"


# --- entry, login, patients ------------------------------------------------------------------

@router.get("/", response_class=HTMLResponse)
def home(principal: CurrentPrincipal) -> Response:
    """The patient list when logged in, else the login page."""
    return RedirectResponse("/patients" if principal.user else "/login", status_code=303)


@router.get("/favicon.ico", include_in_schema=False)
def favicon() -> Response:
    """Browsers ask for /favicon.ico by themselves: the icon of the pages."""
    return RedirectResponse("/static/favicon.svg", status_code=308)


@router.get("/login", response_class=HTMLResponse)
def login_page(request: Request, principal: CurrentPrincipal,
               next: Annotated[str, Query(max_length=300)] = "/patients") -> Response:
    """The login form (posts to /api/v1/auth/login); ``next`` only if it is a path here."""
    return templates.TemplateResponse(request, "login.html",
                                      {"user": principal.user, "next": safe_redirect_path(next),
                                       "detail": ""})


@router.get("/patients", response_class=HTMLResponse)
def patient_list(request: Request, principal: UserPrincipal, db: DbSession,
                 q: Annotated[str, Query(max_length=40)] = "",
                 condition: Annotated[str, Query(pattern="^(|healthy|sci)$")] = "") -> Response:
    """The clinic's patients (every clinic for admins), searchable by code."""
    assert principal.user is not None
    scope = principal.clinic_scope
    view = pages.patient_list_page(db, clinic_id=scope, query=q, condition=condition)
    audit_access(db, principal, "read", "patient_list", "", None, q=q or None,
                 n=len(view["items"]))
    return _page(request, "patients.html", principal, **view)


@router.get("/patients/new", response_class=HTMLResponse)
def patient_new(request: Request, principal: UserPrincipal, db: DbSession) -> Response:
    """The form that creates a patient."""
    return _page(request, "patient_new.html", principal,
                 **pages.new_patient_page(db, is_admin=principal.is_platform_admin))


@router.get("/patients/{patient_id}", response_class=HTMLResponse)
def patient_page(request: Request, patient: PatientDep, principal: UserPrincipal,
                 db: DbSession) -> Response:
    """Profile, sessions and the next session's status."""
    audit_access(db, principal, "read", "patient", patient.id, patient.id)
    return _page(request, "patient.html", principal, **pages.patient_page(db, patient=patient))


@router.get("/sessions/{session_id}", response_class=HTMLResponse)
def session_entry(session: TherapySessionDep, principal: UserPrincipal) -> Response:
    """The page of the step the session is at."""
    return RedirectResponse(f"/sessions/{session.id}/{STEP_PAGES[session.state]}",
                            status_code=303)


def _step_page(state: str) -> Callable[..., Response]:
    slug = STEP_PAGES[state]

    def page(request: Request, session: TherapySessionDep, principal: UserPrincipal,
             db: DbSession) -> Response:
        if session.state != state:
            return RedirectResponse(f"/sessions/{session.id}/{STEP_PAGES[session.state]}",
                                    status_code=303)
        audit_access(db, principal, "read", "session", session.id, session.patient_id,
                     page=slug)
        return _page(request, f"step_{slug.replace('-', '_')}.html", principal, state=state,
                     **pages.wizard_page(db, session=session))

    page.__name__ = f"step_{slug.replace('-', '_')}"
    page.__doc__ = f"Wizard page of the step '{state}'."
    return page


for _state, _slug in STEP_PAGES.items():
    router.add_api_route(f"/sessions/{{session_id}}/{_slug}", _step_page(_state),
                         methods=["GET"], response_class=HTMLResponse)


@router.get("/sessions/{session_id}/report", response_class=HTMLResponse)
def session_report(request: Request, session: TherapySessionDep, principal: UserPrincipal,
                   db: DbSession) -> Response:
    """The printable report of one session (print CSS: plots, metrics, gains, notes)."""
    audit_access(db, principal, "read", "session_report", session.id, session.patient_id)
    return _page(request, "report.html", principal,
                 **report.session_report_page(db, session=session))


@router.get("/patients/{patient_id}/history", response_class=HTMLResponse)
def history_page(request: Request, patient: PatientDep, principal: UserPrincipal,
                 db: DbSession) -> Response:
    """Per-patient history: the paper's tables, RMSE bar plots and every run's plot."""
    audit_access(db, principal, "read", "history", patient.id, patient.id)
    return _page(request, "history.html", principal,
                 **history.history_page(db, patient=patient))


# --- admin -----------------------------------------------------------------------------------

@router.get("/admin", response_class=HTMLResponse)
def admin_home(principal: AdminPrincipal) -> Response:
    """The admin pages start with the users."""
    return RedirectResponse("/admin/users", status_code=303)


@router.get("/admin/users", response_class=HTMLResponse)
def admin_users(request: Request, principal: AdminPrincipal, db: DbSession) -> Response:
    """Users: list, create, (de)activate."""
    return _page(request, "admin_users.html", principal,
                 **pages.admin_users_page(db, clinic_id=principal.clinic_scope))


@router.get("/admin/clinics", response_class=HTMLResponse)
def admin_clinics(request: Request, principal: AdminPrincipal, db: DbSession) -> Response:
    """Clinics: list and create."""
    return _page(request, "admin_clinics.html", principal,
                 **pages.admin_clinics_page(db, clinic_id=principal.clinic_scope))


@router.get("/admin/devices", response_class=HTMLResponse)
def admin_devices(request: Request, principal: AdminPrincipal, db: DbSession) -> Response:
    """Devices: register (token shown once), new token, revoke."""
    return _page(request, "admin_devices.html", principal,
                 **pages.admin_devices_page(db, clinic_id=principal.clinic_scope))


@router.get("/admin/audit", response_class=HTMLResponse)
def admin_audit(request: Request, principal: PlatformPrincipal, db: DbSession,
                query: AuditRequestDep) -> Response:
    """Audit entries, filtered and paged, and the chain check."""
    return _page(request, "admin_audit.html", principal,
                 **pages.admin_audit_page(db, query.filter, limit=query.limit,
                                          before_id=query.before_id, after_id=query.after_id))
