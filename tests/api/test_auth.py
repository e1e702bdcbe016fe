"""Login, logout, CSRF, throttling, roles."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from backend.auth import CSRF_COOKIE, CSRF_HEADER, SESSION_COOKIE
from tests.api.world import PASSWORD, World


def login(world: World, username: str, password: str = PASSWORD) -> TestClient:
    client = TestClient(world.app)
    r = client.post("/api/v1/auth/login", json={"username": username, "password": password})
    assert r.status_code == 200, r.text
    client.headers[CSRF_HEADER] = r.json()["csrf_token"]
    return client


def test_login_sets_httponly_cookie_and_csrf_is_required(world: World) -> None:
    client = TestClient(world.app)
    r = client.post("/api/v1/auth/login", json={"username": "clin_a", "password": PASSWORD})
    assert r.status_code == 200
    set_cookie = r.headers.get_list("set-cookie")
    session_cookie = next(c for c in set_cookie if c.startswith(SESSION_COOKIE + "="))
    assert "httponly" in session_cookie.lower()
    csrf_cookie = next(c for c in set_cookie if c.startswith(CSRF_COOKIE + "="))
    assert "httponly" not in csrf_cookie.lower()
    assert client.get("/api/v1/auth/me").json()["user"]["username"] == "clin_a"
    body = {"code": "P9", "condition": "sci"}
    r = client.post("/api/v1/patients", json=body)  # no CSRF header
    assert r.status_code == 403 and "CSRF" in r.json()["detail"]
    client.headers[CSRF_HEADER] = "forged"
    assert client.post("/api/v1/patients", json=body).status_code == 403
    client.headers[CSRF_HEADER] = r_csrf = client.cookies[CSRF_COOKIE]
    assert r_csrf
    assert client.post("/api/v1/patients", json=body).status_code == 201


def test_logout_ends_the_session(world: World) -> None:
    client = login(world, "clin_a")
    assert client.post("/api/v1/auth/logout").status_code == 200
    assert client.get("/api/v1/auth/me").status_code == 401


@pytest.mark.slow
def test_failed_logins_are_throttled_per_user_and_address(world: World) -> None:
    client = TestClient(world.app)
    for _ in range(5):
        r = client.post("/api/v1/auth/login", json={"username": "clin_a", "password": "nope"})
        assert r.status_code == 401
    r = client.post("/api/v1/auth/login", json={"username": "clin_a", "password": PASSWORD})
    assert r.status_code == 429 and "too many" in r.json()["detail"]
    # another user from the same address is not locked out
    assert client.post("/api/v1/auth/login",
                       json={"username": "admin", "password": PASSWORD}).status_code == 200


def test_clinician_sees_own_clinic_only_admin_sees_all(world: World) -> None:
    world.client("other_clinician").post("/api/v1/patients",
                                         json={"code": "P1", "condition": "sci"})
    mine = world.client("clinician").get("/api/v1/patients").json()
    assert [p["code"] for p in mine["items"]] == ["H1"]
    theirs = world.client("other_clinician").get("/api/v1/patients").json()
    assert [p["code"] for p in theirs["items"]] == ["P1"]
    everyone = world.client("admin").get("/api/v1/patients").json()
    assert sorted(p["code"] for p in everyone["items"]) == ["H1", "P1"]
    r = world.client("other_clinician").get(f"/api/v1/patients/{world.ids['patient']}")
    assert r.status_code == 403 and "another clinic" in r.json()["detail"]
    assert world.client("clinician").get("/api/v1/patients", params={"q": "h"}).json()[
        "total"] == 1


def test_deactivated_user_loses_access(world: World) -> None:
    admin = world.client("admin")
    uid = world.ids["clinician"]
    assert admin.patch(f"/api/v1/users/{uid}", json={"is_active": False}).status_code == 200
    assert world.client("clinician").get("/api/v1/patients").status_code == 401


def test_device_registration_returns_a_working_token_once(world: World) -> None:
    admin = world.client("admin")
    r = admin.post("/api/v1/devices", json={"name": "bridge C", "clinic_id":
                                            world.ids["clinic_a"]})
    assert r.status_code == 201
    token = r.json()["token"]
    dev = TestClient(world.app, headers={"Authorization": f"Bearer {token}"})
    assert dev.post("/api/v1/device/heartbeat", json={"state": "idle"}).json()[
        "device_id"] == r.json()["id"]
    assert all("token" not in d for d in admin.get("/api/v1/devices").json())
    rotated = admin.post(f"/api/v1/devices/{r.json()['id']}/token").json()["token"]
    assert dev.post("/api/v1/device/heartbeat", json={}).status_code == 401
    dev.headers["Authorization"] = f"Bearer {rotated}"
    assert dev.post("/api/v1/device/heartbeat", json={}).status_code == 200


def test_bad_input_is_a_4xx_with_a_message(world: World) -> None:
    clin = world.client("clinician")
    r = clin.post("/api/v1/patients", json={"code": "H1", "condition": "healthy"})
    assert r.status_code == 409 and "already used" in r.json()["detail"]
    r = clin.post("/api/v1/patients", json={"code": "bad code!", "condition": "healthy"})
    assert r.status_code == 422 and "code" in r.json()["detail"]
    r = clin.post("/api/v1/patients", content=b"{not json", headers={
        "Content-Type": "application/json"})
    assert r.status_code == 422 and "JSON" in r.json()["detail"]
    r = world.client("admin").post("/api/v1/users", json={
        "username": "x1", "password": "long-enough", "role": "clinician", "clinic_id": 99999})
    assert r.status_code == 404 and "clinic 99999" in r.json()["detail"]
    r = clin.delete(f"/api/v1/patients/{world.ids['patient']}")
    assert r.status_code == 409 and "cannot be deleted" in r.json()["detail"]
