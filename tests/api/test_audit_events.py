"""Every security event is in the audit log with who, when and from where; the last active
admin stays."""

from __future__ import annotations

from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.auth import CSRF_HEADER
from backend.models import AuditEntry, utcnow
from tests.api.world import PASSWORD, World


def entries(db: Session) -> list[AuditEntry]:
    db.expire_all()
    return list(db.scalars(select(AuditEntry).order_by(AuditEntry.id)))


def test_account_device_and_clinic_administration_is_audited(world: World, db: Session) -> None:
    admin = world.client("admin")
    started = utcnow()
    clinic = admin.post("/api/v1/clinics", json={"name": "Clinic C"}).json()
    user = admin.post("/api/v1/users", json={"username": "newbie", "password": "a-password-1",
                                             "role": "clinician", "clinic_id": clinic["id"]})
    uid = user.json()["id"]
    assert admin.patch(f"/api/v1/users/{uid}", json={"role": "admin"}).status_code == 200
    assert admin.patch(f"/api/v1/users/{uid}", json={"password": "another-pass"}).status_code \
        == 200
    assert admin.patch(f"/api/v1/users/{uid}", json={"is_active": False}).status_code == 200
    device = admin.post("/api/v1/devices", json={"name": "chair 9", "clinic_id": clinic["id"]})
    did = device.json()["id"]
    assert admin.post(f"/api/v1/devices/{did}/token").status_code == 200
    assert admin.post(f"/api/v1/devices/{did}/revoke").status_code == 200
    got = [(e.action, e.resource, e.resource_id) for e in entries(db)]
    assert got == [("create", "clinic", str(clinic["id"])), ("create", "user", str(uid)),
                   ("role_change", "user", str(uid)), ("password_reset", "user", str(uid)),
                   ("deactivate", "user", str(uid)), ("create", "device", str(did)),
                   ("rotate_token", "device", str(did)), ("revoke", "device", str(did))]
    for e in entries(db):
        assert e.actor_kind == "user" and e.actor_id == world.ids["admin"]
        assert e.ip == "testclient" and e.at >= started
        assert "password" not in str(e.detail).replace("password_reset", "")
    role = next(e for e in entries(db) if e.action == "role_change")
    assert role.detail == {"username": "newbie", "old": "clinician", "new": "admin"}


def test_logins_failures_logouts_and_denials_are_audited(world: World, db: Session) -> None:
    client = TestClient(world.app)
    assert client.post("/api/v1/auth/login",
                       json={"username": "clin_a", "password": "wrong"}).status_code == 401
    assert client.post("/api/v1/auth/login",
                       json={"username": "ghost", "password": "wrong"}).status_code == 401
    r = client.post("/api/v1/auth/login", json={"username": "clin_a", "password": PASSWORD})
    client.headers[CSRF_HEADER] = r.json()["csrf_token"]
    assert client.get("/api/v1/users").status_code == 403  # a clinician on an admin route
    assert client.post("/api/v1/patients", json={"code": "X1", "condition": "sci"},
                       headers={CSRF_HEADER: "forged"}).status_code == 403
    assert client.post("/api/v1/auth/logout").status_code == 200
    log = entries(db)
    assert [(e.action, e.detail.get("reason")) for e in log] == [
        ("login_failed", "wrong password"), ("login_failed", "unknown user"), ("login", None),
        ("denied", "only an admin may do this"), ("denied", log[4].detail["reason"]),
        ("logout", None)]
    assert "CSRF" in log[4].detail["reason"] and log[4].detail["route"] == "POST /api/v1/patients"
    assert log[0].detail["username"] == "clin_a" and log[0].actor_kind == "anonymous"
    assert log[2].actor_id == log[3].actor_id == log[5].actor_id == world.ids["clinician"]
    assert log[3].detail["route"] == "GET /api/v1/users"
    assert all(e.ip == "testclient" for e in log)


def test_the_last_active_admin_can_be_neither_deactivated_nor_demoted(world: World) -> None:
    admin, aid = world.client("admin"), world.ids["admin"]
    r = admin.patch(f"/api/v1/users/{aid}", json={"is_active": False})
    assert r.status_code == 409 and "last active admin" in r.json()["detail"]
    r = admin.patch(f"/api/v1/users/{aid}", json={"role": "clinician"})
    assert r.status_code == 409
    other = admin.post("/api/v1/users", json={"username": "second", "password": "a-password-2",
                                              "role": "admin", "clinic_id": world.ids["clinic_a"]})
    assert admin.patch(f"/api/v1/users/{other.json()['id']}",
                       json={"is_active": False}).status_code == 200
    assert admin.patch(f"/api/v1/users/{aid}", json={"is_active": False}).status_code == 409
    assert admin.get("/api/v1/auth/me").status_code == 200  # still there
