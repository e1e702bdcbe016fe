"""A clinic admin manages their own clinic only; a platform admin every clinic."""

from __future__ import annotations

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.models import AuditEntry
from tests.api.world import World


@pytest.mark.slow
def test_a_clinic_admin_sees_and_manages_their_own_clinic_only(world: World,
                                                                db: Session) -> None:
    b_admin, ids = world.client("clinic_admin"), world.ids
    assert {u["clinic_id"] for u in b_admin.get("/api/v1/users").json()} == {ids["clinic_b"]}
    assert [c["id"] for c in b_admin.get("/api/v1/clinics").json()] == [ids["clinic_b"]]
    assert {d["clinic_id"] for d in b_admin.get("/api/v1/devices").json()} == {ids["clinic_b"]}
    # the patients of clinic A are not theirs
    r = b_admin.get(f"/api/v1/patients/{ids['patient']}")
    assert r.status_code == 403 and "another clinic" in r.json()["detail"]
    assert b_admin.get("/api/v1/patients").json()["total"] == 0
    new = {"username": "nurse_b", "password": "a-password-1", "role": "clinician"}
    assert b_admin.post("/api/v1/users", json={**new, "clinic_id": ids["clinic_b"]}) \
        .status_code == 201
    r = b_admin.post("/api/v1/users", json={**new, "username": "x", "clinic_id": ids["clinic_a"]})
    assert r.status_code == 403
    r = b_admin.post("/api/v1/users", json={**new, "username": "y", "role": "platform_admin",
                                            "clinic_id": ids["clinic_b"]})
    assert r.status_code == 403 and "platform admin" in r.json()["detail"]
    r = b_admin.patch(f"/api/v1/users/{ids['clinician']}", json={"is_active": False})
    assert r.status_code == 403  # a clinician of clinic A
    r = b_admin.patch(f"/api/v1/users/{ids['clinic_admin']}", json={"role": "platform_admin"})
    assert r.status_code == 403  # no self-promotion
    assert b_admin.post(f"/api/v1/devices/{ids['device']}/revoke").status_code == 403
    assert b_admin.post("/api/v1/clinics", json={"name": "Mine"}).status_code == 403
    assert b_admin.get("/api/v1/audit").status_code == 403
    assert world.client("clinician").get("/api/v1/auth/me").status_code == 200  # untouched
    db.expire_all()
    denied = db.scalars(select(AuditEntry).where(AuditEntry.action == "denied",
                                                 AuditEntry.actor_id == ids["clinic_admin"]))
    assert len(list(denied)) >= 7  # each refusal is in the log


def test_a_platform_admin_manages_every_clinic(world: World) -> None:
    admin, ids = world.client("admin"), world.ids
    assert {u["clinic_id"] for u in admin.get("/api/v1/users").json()} == \
        {ids["clinic_a"], ids["clinic_b"]}
    r = admin.patch(f"/api/v1/users/{ids['clinic_admin']}", json={"full_name": "B's admin"})
    assert r.status_code == 200
    r = admin.post("/api/v1/users", json={"username": "root2", "password": "a-password-1",
                                          "role": "platform_admin",
                                          "clinic_id": ids["clinic_b"]})
    assert r.status_code == 201
    assert admin.get(f"/api/v1/patients/{ids['patient']}").status_code == 200


def test_admin_pages_follow_the_scope(world: World) -> None:
    b_admin = world.client("clinic_admin")
    users = b_admin.get("/admin/users")
    assert users.status_code == 200 and "clin_a" not in users.text and "clin_b" in users.text
    assert 'href="/admin/audit"' not in users.text
    assert 'value="platform_admin"' not in users.text
    assert b_admin.get("/admin/audit").status_code == 403
    assert 'id="clinic-form"' not in b_admin.get("/admin/clinics").text
    assert 'id="clinic-form"' in world.client("admin").get("/admin/clinics").text
