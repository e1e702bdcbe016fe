"""HTTP-level defences: same-origin redirect targets after login, security headers on every
answer, /docs with local assets (off in production), the production secret key rules."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from backend.app import create_app
from backend.security import real_client_address, safe_redirect_path, warn_untrusted_forwarder
from backend.settings import DEFAULT_SECRET_KEY, Settings
from tests.api.world import World

OFF_SITE = [
    "/\\example.invalid/x", "/\t/example.invalid/x", "/\n/example.invalid/x",
    "//example.invalid", "///example.invalid", "https://example.invalid/x",
    "http:example.invalid", "javascript:alert(1)",
    "example.invalid", "/%5Cexample.invalid/x", " /x", "/x y", "/{csrf_token}", "",
    "\\\\example.invalid", "data:text/html,hi",
]
"""Redirect targets that must not be followed (decoded as the query parser gives them; the
percent-encoded one stays a same-origin path once decoded, so it is accepted as such)."""


@pytest.mark.parametrize("target", [t for t in OFF_SITE if "%" not in t])
def test_redirect_targets_off_this_origin_fall_back_to_the_patient_list(target: str) -> None:
    assert safe_redirect_path(target) == "/patients"


@pytest.mark.parametrize("target", ["/patients/3", "/sessions/2/rho?x=1#top", "/admin/audit",
                                    "/%5Cexample.invalid/x"])
def test_paths_of_this_origin_are_kept(target: str) -> None:
    assert safe_redirect_path(target) == target


@pytest.mark.parametrize("raw_query", ["/%5Cexample.invalid/x", "/%09/example.invalid/x",
                                       "//example.invalid/x", "/\\example.invalid/x",
                                       "https://example.invalid/x", "%2F%2Fexample.invalid",
                                       "/%0A/example.invalid", "javascript:alert(1)"])
def test_login_page_passes_only_same_origin_paths_to_the_form(world: World,
                                                              raw_query: str) -> None:
    r = world.client("anon").get(f"/login?next={raw_query}")
    assert r.status_code == 200
    assert re.search(r'data-next="/patients"', r.text), r.text


def test_login_page_keeps_a_path_of_this_origin(world: World) -> None:
    r = world.client("anon").get("/login?next=/patients/new")
    assert 'data-next="/patients/new"' in r.text


def _assert_security_headers(headers: object, *, no_store: bool = True) -> None:
    h = headers  # httpx.Headers
    csp = h["content-security-policy"]  # type: ignore[index]
    assert "script-src 'self'" in csp and "frame-ancestors 'none'" in csp
    assert "unsafe-inline" not in csp.split("script-src")[1].split(";")[0]
    assert h["x-frame-options"] == "DENY"  # type: ignore[index]
    assert h["x-content-type-options"] == "nosniff"  # type: ignore[index]
    assert h["referrer-policy"] == "same-origin"  # type: ignore[index]
    if no_store:
        assert h["cache-control"] == "no-store"  # type: ignore[index]


@pytest.mark.slow
def test_every_kind_of_answer_has_the_security_headers(world: World) -> None:
    clinician, anon = world.client("clinician"), world.client("anon")
    pid = world.ids["patient"]
    answers = [clinician.get("/patients"), clinician.get(f"/patients/{pid}"),
               clinician.get(f"/api/v1/patients/{pid}"), anon.get("/login"),
               anon.get("/api/v1/patients"), anon.get("/no/such/page"),
               world.client("other_clinician").get(f"/api/v1/patients/{pid}"),
               clinician.post("/api/v1/patients", json={"code": "!"}),
               clinician.post("/api/v1/patients", content=b"x" * (3 * 1024 * 1024),
                              headers={"content-type": "application/json"}),
               anon.get("/healthz"), anon.get("/openapi.json")]
    assert [a.status_code for a in answers] == [200, 200, 200, 200, 401, 404, 403, 422, 413,
                                                200, 200]
    for answer in answers:
        _assert_security_headers(answer.headers)
    static = anon.get("/static/js/app.js")
    assert static.status_code == 200
    _assert_security_headers(static.headers, no_store=False)


def test_no_template_has_an_inline_script_or_handler() -> None:
    templates = Path(__file__).resolve().parents[2] / "frontend" / "templates"
    for path in templates.glob("*.html"):
        text = path.read_text()
        for tag in re.findall(r"<script\b[^>]*>", text):
            assert "src=" in tag or 'type="application/json"' in tag, f"{path.name}: {tag}"
        assert not re.search(r"\son[a-z]+=", text), f"{path.name}: inline event handler"
        assert "javascript:" not in text


def test_docs_use_local_assets_in_development(world: World) -> None:
    anon = world.client("anon")
    page = anon.get("/docs")
    assert page.status_code == 200
    assert "cdn" not in page.text.lower() and "<script>" not in page.text
    for src in re.findall(r'(?:src|href)="([^"]+)"', page.text):
        assert src.startswith("/"), src
        assert anon.get(src).status_code == 200, src


def test_production_serves_no_docs(migrated_url: str, tmp_path: Path) -> None:
    settings = Settings(DATABASE_URL=migrated_url, SECRET_KEY="p" * 16 + "roduction-key-32",
                        NMES_ENV="production", NMES_DATA_DIR=str(tmp_path))
    app = create_app(settings)
    try:
        client = TestClient(app)
        assert client.get("/docs").status_code == 404
        assert client.get("/redoc").status_code == 404
        assert client.get("/vendor/swagger-ui/swagger-ui-bundle.js").status_code == 404
        assert "strict-transport-security" in client.get("/healthz").headers
    finally:
        app.state.engine.dispose()


@pytest.mark.parametrize("key", ["", "x", "s3cret", "a" * 31, DEFAULT_SECRET_KEY, "changeme",
                                 "0" * 64])
def test_production_refuses_short_or_known_secret_keys(key: str) -> None:
    with pytest.raises(ValidationError, match="SECRET_KEY"):
        Settings(NMES_ENV="production", SECRET_KEY=key)


def test_production_accepts_a_random_key_and_development_anything() -> None:
    assert Settings(NMES_ENV="production", SECRET_KEY="k" * 20 + "-random-enough").env == \
        "production"
    assert Settings(NMES_ENV="development", SECRET_KEY="x").secret_key == "x"


def test_forwarded_for_is_believed_only_from_a_trusted_proxy() -> None:
    proxies = Settings(NMES_TRUSTED_PROXIES="10.0.0.2, 192.168.0.0/24").trusted_proxies
    assert real_client_address("203.0.113.9", ["198.51.100.1"], proxies) == "203.0.113.9"
    assert real_client_address("10.0.0.2", ["198.51.100.1"], proxies) == "198.51.100.1"
    # what the client wrote at the left is not the address the proxy saw
    assert real_client_address("10.0.0.2", ["1.2.3.4, 198.51.100.1"], proxies) == "198.51.100.1"
    assert real_client_address("10.0.0.2", ["198.51.100.1, 192.168.0.7"], proxies) == \
        "198.51.100.1"
    assert real_client_address("10.0.0.2", ["not-an-ip"], proxies) == "10.0.0.2"
    assert real_client_address("10.0.0.2", [], proxies) == "10.0.0.2"
    assert real_client_address("10.0.0.2", ["198.51.100.1"], []) == "10.0.0.2"


def test_a_proxy_left_out_of_the_trusted_ones_is_named_in_a_warning(
        caplog: pytest.LogCaptureFixture) -> None:
    proxies = Settings(NMES_TRUSTED_PROXIES="10.0.0.2").trusted_proxies
    with caplog.at_level(logging.WARNING, logger="backend.security"):
        assert not warn_untrusted_forwarder("10.0.0.2", ["198.51.100.1"], proxies)  # trusted
        assert not warn_untrusted_forwarder("192.0.2.50", [], proxies)  # no header: a client
        assert warn_untrusted_forwarder("192.0.2.50", ["198.51.100.1"], proxies)
        assert not warn_untrusted_forwarder("192.0.2.50", ["198.51.100.2"], proxies)  # once
    assert [r.getMessage() for r in caplog.records] == [
        "requests from 192.0.2.50 carry X-Forwarded-For, but 192.0.2.50 is not in "
        "NMES_TRUSTED_PROXIES: the header is ignored and every client behind it shares its "
        "address (login throttling, audit log); list the proxy's address if it is yours"]


def test_a_rho_step_lasts_at_most_the_specs_4_s(world: World) -> None:
    from backend.models import Run

    with world.app.state.sessionmaker() as db:  # free the session for a new run
        run = db.get(Run, world.ids["run"])
        assert run is not None
        run.status = "cancelled"
        db.commit()
    clinician, sid = world.client("clinician"), world.ids["session"]
    body = {"kind": "rho_test", "mode": "single", "pw_us": 120, "pw_upper_us": 300}
    r = clinician.post(f"/api/v1/sessions/{sid}/runs", json={**body, "duration_s": 300})
    assert r.status_code == 422 and "duration_s must be in (0, 4] s" in r.json()["detail"]
    r = clinician.post(f"/api/v1/sessions/{sid}/runs", json={**body, "duration_s": 4})
    assert r.status_code == 201 and r.json()["duration_s"] == 4


@pytest.mark.parametrize("field,value", [("injury_date", 0), ("injury_date", 1_700_000_000),
                                         ("injury_date", "2020-01-01T10:00:00"),
                                         ("injury_date", True), ("birth_year", True),
                                         ("birth_year", "1990"), ("code", None),
                                         ("condition", None), ("notes", None)])
def test_patient_fields_are_strict(world: World, field: str, value: object) -> None:
    pid = world.ids["patient"]
    clinician = world.client("clinician")
    before = clinician.get(f"/api/v1/patients/{pid}").json()
    r = clinician.patch(f"/api/v1/patients/{pid}", json={field: value})
    assert r.status_code == 422, r.text
    assert field in r.json()["detail"]
    after = clinician.get(f"/api/v1/patients/{pid}").json()
    assert {k: v for k, v in after.items() if k != "updated_at"} == \
        {k: v for k, v in before.items() if k != "updated_at"}
    r = clinician.post("/api/v1/patients", json={"code": "N1", "condition": "sci",
                                                  field: value})
    assert r.status_code == 422


def test_patch_schema_nullability_matches_the_handler(world: World) -> None:
    schema = world.client("anon").get("/openapi.json").json()["components"]["schemas"]
    patch = schema["PatientPatch"]["properties"]
    for name in ("code", "condition", "notes"):
        assert "anyOf" not in patch[name] and "default" not in patch[name], patch[name]
    assert any(alt.get("type") == "null" for alt in patch["injury_date"]["anyOf"])
    pid = world.ids["patient"]
    r = world.client("clinician").patch(f"/api/v1/patients/{pid}",
                                        json={"injury_date": "2024-02-29", "sex": None})
    assert r.status_code == 200 and r.json()["injury_date"] == "2024-02-29"
    r = world.client("clinician").patch(f"/api/v1/patients/{pid}", json={"injury_date": None})
    assert r.status_code == 200 and r.json()["injury_date"] is None


def test_numbers_are_json_numbers(world: World) -> None:
    sid = world.ids["session"]
    r = world.client("clinician").post(f"/api/v1/sessions/{sid}/rho",
                                       json={"rho_min_us": "120", "rho_max_us": True})
    assert r.status_code == 422
    assert "rho_min_us" in r.json()["detail"] and "rho_max_us" in r.json()["detail"]
