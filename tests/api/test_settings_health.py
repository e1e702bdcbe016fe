"""Settings rules and the health endpoints."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from backend.settings import Settings
from tests.api.world import World


def test_production_refuses_the_default_secret(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SECRET_KEY", raising=False)
    with pytest.raises(ValidationError, match="SECRET_KEY"):
        Settings(NMES_ENV="production")
    assert Settings(NMES_ENV="production", SECRET_KEY="s3cret-" + "k" * 32).secure_cookies is True


def test_default_database_is_an_sqlite_file_under_the_data_dir(
        tmp_path: object, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DATABASE_URL", raising=False)
    s = Settings(NMES_DATA_DIR=str(tmp_path))
    assert s.database_url == f"sqlite:///{tmp_path}/nmes.sqlite3"


def test_healthz_and_readyz(world: World) -> None:
    anon = world.client("anon")
    assert anon.get("/healthz").json() == {"status": "ok"}
    ready = anon.get("/readyz")
    assert ready.status_code == 200
    assert ready.json()["database"] == "ok" and ready.json()["broker"] == "not configured"


def test_readyz_reports_an_unreachable_broker(world: World) -> None:
    world.app.state.settings = world.app.state.settings.model_copy(
        update={"celery_broker_url": "redis://127.0.0.1:1/0"})
    try:
        r = world.client("anon").get("/readyz")
        assert r.status_code == 503 and r.json()["broker"].startswith("error")
    finally:
        world.app.state.settings = world.app.state.settings.model_copy(
            update={"celery_broker_url": None})


def test_openapi_documents_every_api_route(world: World) -> None:
    paths = world.client("anon").get("/openapi.json").json()["paths"]
    assert "/api/v1/device/runs/{run_id}/chunks/{seq}" in paths
    put = paths["/api/v1/device/runs/{run_id}/chunks/{seq}"]["put"]
    assert {"200", "201", "409", "413", "422"} <= set(put["responses"])
