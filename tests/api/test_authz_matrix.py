"""Authorization matrix: every route of the app against six callers.

The routes are enumerated from the app, so a new route that is missing from ``MATRIX`` fails
the test. Allowed callers must not get 401/403; the others must get 401 (anonymous) or 403.
"""

from __future__ import annotations

import re

import pytest
from fastapi.routing import iter_route_contexts
from sqlalchemy.orm import Session

from backend.models import Run
from backend.services import accounts, modeling, sessions
from tests.api.world import PASSWORD, World, chunk_body

CALLERS = ("anon", "clinician", "other_clinician", "admin", "clinic_admin", "device",
           "other_device")
PUBLIC = frozenset(CALLERS)
CLINIC = frozenset({"clinician", "admin"})
"""clinic A's users and the platform admin (clinic B's admin is refused A's patients)"""
USERS = frozenset({"clinician", "other_clinician", "admin", "clinic_admin"})
ADMIN = frozenset({"admin", "clinic_admin"})
"""role-level admin routes: lists scoped to the admin's clinic, creation in it"""
ADMIN_A = frozenset({"admin"})
"""admin actions on a clinic-A resource: the platform admin only (clinic B's admin is refused)"""
PLATFORM = frozenset({"admin"})
"""clinics, the audit log: platform admins"""
DEVICE = frozenset({"device"})
DEVICES = frozenset({"device", "other_device"})
ANY = USERS | DEVICES

MATRIX: dict[tuple[str, str], frozenset[str]] = {
    ("GET", "/openapi.json"): PUBLIC,
    ("GET", "/docs"): PUBLIC,
    ("GET", "/healthz"): PUBLIC,
    ("GET", "/readyz"): PUBLIC,
    ("GET", "/metrics"): ADMIN,
    ("POST", "/api/v1/auth/login"): PUBLIC,
    ("POST", "/api/v1/auth/logout"): USERS,
    ("GET", "/api/v1/auth/me"): ANY,
    ("GET", "/api/v1/clinics"): ADMIN,
    ("POST", "/api/v1/clinics"): PLATFORM,
    ("PATCH", "/api/v1/clinics/{clinic_id}"): ADMIN_A,
    ("GET", "/api/v1/users"): ADMIN,
    ("POST", "/api/v1/users"): ADMIN,
    ("PATCH", "/api/v1/users/{user_id}"): ADMIN_A,
    ("GET", "/api/v1/devices"): ADMIN,
    ("POST", "/api/v1/devices"): ADMIN,
    ("POST", "/api/v1/devices/{device_id}/revoke"): ADMIN_A,
    ("POST", "/api/v1/devices/{device_id}/token"): ADMIN_A,
    ("GET", "/api/v1/audit"): PLATFORM,
    ("GET", "/api/v1/audit/verify"): PLATFORM,
    ("GET", "/api/v1/patients"): USERS,
    ("POST", "/api/v1/patients"): USERS,
    ("GET", "/api/v1/patients/{patient_id}"): CLINIC,
    ("PATCH", "/api/v1/patients/{patient_id}"): CLINIC,
    ("DELETE", "/api/v1/patients/{patient_id}"): CLINIC,
    ("GET", "/api/v1/patients/{patient_id}/sessions"): CLINIC,
    ("POST", "/api/v1/patients/{patient_id}/sessions"): CLINIC,
    ("GET", "/api/v1/patients/{patient_id}/models"): CLINIC,
    ("GET", "/api/v1/patients/{patient_id}/training-runs"): CLINIC,
    ("GET", "/api/v1/patients/{patient_id}/jobs"): CLINIC,
    ("POST", "/api/v1/patients/{patient_id}/jobs"): CLINIC,
    ("POST", "/api/v1/patients/{patient_id}/import"): CLINIC,
    ("GET", "/api/v1/patients/{patient_id}/export.zip"): CLINIC,
    ("GET", "/api/v1/patients/{patient_id}/export/fhir"): CLINIC,
    ("GET", "/api/v1/sessions/{session_id}"): CLINIC,
    ("POST", "/api/v1/sessions/{session_id}/setup"): CLINIC,
    ("POST", "/api/v1/sessions/{session_id}/motor-point"): CLINIC,
    ("POST", "/api/v1/sessions/{session_id}/rho"): CLINIC,
    ("POST", "/api/v1/sessions/{session_id}/identification/complete"): CLINIC,
    ("POST", "/api/v1/sessions/{session_id}/tuning/complete"): CLINIC,
    ("POST", "/api/v1/sessions/{session_id}/close"): CLINIC,
    ("PATCH", "/api/v1/sessions/{session_id}/feedback"): CLINIC,
    ("GET", "/api/v1/sessions/{session_id}/runs"): CLINIC,
    ("POST", "/api/v1/sessions/{session_id}/runs"): CLINIC,
    ("GET", "/api/v1/sessions/{session_id}/tuning-results"): CLINIC,
    ("POST", "/api/v1/sessions/{session_id}/tuning-results"): CLINIC,
    ("GET", "/api/v1/tuning-results/{tuning_id}"): CLINIC,
    ("POST", "/api/v1/tuning-results/{tuning_id}/choose"): CLINIC,
    ("GET", "/api/v1/runs/{run_id}"): CLINIC,
    ("POST", "/api/v1/runs/{run_id}/confirm"): CLINIC,
    ("POST", "/api/v1/runs/{run_id}/stop"): CLINIC,
    ("PATCH", "/api/v1/runs/{run_id}/feedback"): CLINIC,
    ("POST", "/api/v1/runs/{run_id}/void"): ADMIN_A,
    ("GET", "/api/v1/runs/{run_id}/samples"): CLINIC,
    ("GET", "/api/v1/runs/{run_id}/samples.csv"): CLINIC,
    ("GET", "/api/v1/runs/{run_id}/metrics"): CLINIC,
    ("GET", "/api/v1/runs/{run_id}/live"): CLINIC,
    ("GET", "/api/v1/models/{model_id}"): CLINIC,
    ("GET", "/api/v1/models/{model_id}/weights"): CLINIC,
    ("GET", "/api/v1/jobs/{job_id}"): CLINIC,
    ("POST", "/api/v1/jobs/{job_id}/cancel"): CLINIC,
    ("POST", "/api/v1/device/heartbeat"): DEVICES,
    ("GET", "/api/v1/device/runs/next"): DEVICES,
    ("GET", "/api/v1/device/runs/{run_id}"): DEVICE,
    ("POST", "/api/v1/device/runs/{run_id}/started"): DEVICE,
    ("PUT", "/api/v1/device/runs/{run_id}/chunks/{seq}"): DEVICE,
    ("POST", "/api/v1/device/runs/{run_id}/finish"): DEVICE,
    ("GET", "/api/v1/device/runs/{run_id}/commands"): DEVICE,
    # HTML pages of the clinician UI (backend/routers/ui.py)
    ("GET", "/"): PUBLIC,
    ("GET", "/login"): PUBLIC,
    ("GET", "/favicon.ico"): PUBLIC,
    ("GET", "/patients"): USERS,
    ("GET", "/patients/new"): USERS,
    ("GET", "/patients/{patient_id}"): CLINIC,
    ("GET", "/patients/{patient_id}/history"): CLINIC,
    ("GET", "/sessions/{session_id}"): CLINIC,
    ("GET", "/sessions/{session_id}/report"): CLINIC,
    ("GET", "/sessions/{session_id}/setup"): CLINIC,
    ("GET", "/sessions/{session_id}/motor-point"): CLINIC,
    ("GET", "/sessions/{session_id}/rho"): CLINIC,
    ("GET", "/sessions/{session_id}/identification"): CLINIC,
    ("GET", "/sessions/{session_id}/tuning"): CLINIC,
    ("GET", "/sessions/{session_id}/controlled"): CLINIC,
    ("GET", "/sessions/{session_id}/summary"): CLINIC,
    ("GET", "/admin"): ADMIN,
    ("GET", "/admin/users"): ADMIN,
    ("GET", "/admin/clinics"): ADMIN,
    ("GET", "/admin/devices"): ADMIN,
    ("GET", "/admin/audit"): PLATFORM,
}

# bodies that pass validation where it matters (an allowed caller then reaches the service)
BODIES = {
    "/api/v1/device/runs/{run_id}/chunks/{seq}": chunk_body(0.0, 5),
    "/api/v1/device/runs/{run_id}/finish": {"status": "completed", "n_chunks": 1,
                                            "n_samples": 5},
    "/api/v1/auth/login": {"username": "clin_a", "password": PASSWORD},
    "/api/v1/clinics/{clinic_id}": {"timezone": "Europe/Zurich"},
}


def app_routes(world: World) -> list[tuple[str, str]]:
    """(method, path) of every route the app serves."""
    out = []
    for ctx in iter_route_contexts(world.app.routes):
        for method in sorted(getattr(ctx, "methods", None) or ()):
            if method != "HEAD":
                out.append((method, ctx.path))
    return out


def test_every_route_is_in_the_matrix(world: World) -> None:
    routes = set(app_routes(world))
    missing = sorted(routes - set(MATRIX))
    stale = sorted(set(MATRIX) - routes)
    assert not missing, f"routes missing from the authorization matrix: {missing}"
    assert not stale, f"matrix entries without a route: {stale}"


@pytest.fixture
def params(world: World, db: Session) -> dict[str, int]:
    """Ids to fill the path parameters (spare user and device for the admin actions)."""
    s = sessions.get_session(db, session_id=world.ids["session"])
    mv = modeling.create_model_version(db, patient_id=s.patient_id, weights=b"w", run_ids=[],
                                       metrics={})
    tr = modeling.create_tuning_result(db, session=s, reference="sine", settings={},
                                       candidates=[{"gains": {"alpha1": 1, "alpha2": 2,
                                                              "ks": 30, "beta": 5}}])
    job = modeling.create_job(db, kind="train_model", patient=s.patient, requested_by_id=None)
    spare_user = accounts.create_user(db, username="spare", password="spare-password",
                                      role="clinician", clinic_id=world.ids["clinic_a"])
    spare_dev, _ = accounts.create_device(db, name="spare", clinic_id=world.ids["clinic_a"])
    cancelled = Run(patient_id=s.patient_id, session_id=s.id, device_id=world.ids["device"],
                    kind="rho_test", pw_upper_us=300, duration_s=4, ts_s=0.02,
                    status="cancelled")
    db.add(cancelled)
    db.commit()
    return {"patient_id": world.ids["patient"], "session_id": s.id, "run_id": world.ids["run"],
            "model_id": mv.id, "tuning_id": tr.id, "job_id": job.id, "user_id": spare_user.id,
            "device_id": spare_dev.id, "seq": 0, "live_run_id": cancelled.id,
            "clinic_id": world.ids["clinic_a"]}


def _url(path: str, params: dict[str, int]) -> str:
    if path.endswith("/live"):  # a finished run's stream ends at once
        path = path.replace("{run_id}", str(params["live_run_id"]))
    return re.sub(r"\{(\w+)\}", lambda m: str(params[m.group(1)]), path)


@pytest.mark.slow
def test_authorization_matrix(world: World, params: dict[str, int]) -> None:
    routes = sorted(app_routes(world), key=lambda r: r[1].endswith("/logout"))  # logout last
    failures = []
    for method, path in routes:
        allowed = MATRIX[(method, path)]
        for caller in CALLERS:
            client = world.client(caller)
            body = BODIES.get(path, {}) if method in ("POST", "PUT", "PATCH") else None
            cookies = dict(client.cookies)
            r = client.request(method, _url(path, params), json=body)
            client.cookies.clear()  # a login must not turn this caller into someone else
            for name, value in cookies.items():
                client.cookies.set(name, value)
            denied = r.status_code in (401, 403)
            if caller in allowed and denied:
                failures.append(f"{caller} {method} {path}: refused {r.status_code} {r.text}")
            if caller not in allowed:
                want = 401 if caller == "anon" else 403
                if r.status_code != want:
                    failures.append(f"{caller} {method} {path}: got {r.status_code}, "
                                    f"want {want}")
            assert r.status_code < 500, f"{caller} {method} {path}: {r.status_code} {r.text}"
    assert not failures, "\n".join(failures)
