"""Production mode refuses the default secret, and the API never migrates with --no-migrate."""

from __future__ import annotations

import subprocess
from pathlib import Path

import httpx
import pytest
from sqlalchemy import inspect

from backend.db import make_engine
from tests.support import REPO_ROOT, free_port
from tests.support.processes import Processes, base_env, nmes


# one process per command: `nmes serve` in the fast tier, the others with the slow ones (the
# refusal itself is Settings', tested in process in tests/api/test_settings_health.py)
@pytest.mark.parametrize("command", [
    ["serve", "--no-migrate"],
    pytest.param(["migrate"], marks=pytest.mark.slow),
    pytest.param(["worker", "--pool", "solo"], marks=pytest.mark.slow)])
def test_production_refuses_to_start_with_the_default_secret(command: list[str],
                                                             tmp_path: Path) -> None:
    env = base_env(NMES_ENV="production", DATABASE_URL=f"sqlite:///{tmp_path / 'x.sqlite3'}",
                   NMES_DATA_DIR=str(tmp_path))
    result = subprocess.run(nmes(*command), cwd=REPO_ROOT, env=env, capture_output=True,
                            text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert result.returncode == 2, result.stderr  # a clear refusal, not a crash
    assert "refuses the default SECRET_KEY" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "x.sqlite3").exists()  # nothing was created or migrated


@pytest.mark.parametrize("command", [
    ["serve", "--no-migrate"], pytest.param(["migrate"], marks=pytest.mark.slow)])
@pytest.mark.slow
def test_production_refuses_a_short_secret(command: list[str], tmp_path: Path) -> None:
    env = base_env(NMES_ENV="production", DATABASE_URL=f"sqlite:///{tmp_path / 'x.sqlite3'}",
                   NMES_DATA_DIR=str(tmp_path), SECRET_KEY="x")
    result = subprocess.run(nmes(*command), cwd=REPO_ROOT, env=env, capture_output=True,
                            text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert result.returncode == 2, result.stderr
    assert "shorter than 32 bytes" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "x.sqlite3").exists()  # nothing was created or migrated


@pytest.mark.slow  # nmes serve and nmes migrate as processes
def test_the_api_with_no_migrate_leaves_the_schema_to_nmes_migrate(
        processes: Processes, tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'prod.sqlite3'}"
    env = base_env(NMES_ENV="production", SECRET_KEY="a-production-secret-for-the-tests-0123",
                   DATABASE_URL=url, NMES_DATA_DIR=str(tmp_path))
    port = free_port()
    processes.start("api", nmes("serve", "--no-migrate", "--no-worker", "--port", str(port)), env)
    processes.wait_http("api", f"http://127.0.0.1:{port}/healthz")
    engine = make_engine(url)
    assert inspect(engine).get_table_names() == []  # serving did not create the schema
    ready = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=10)
    assert ready.status_code == 200  # it connects; it just does not touch the schema
    assert inspect(engine).get_table_names() == []
    processes.stop_all()
    assert processes.start("migrate", nmes("migrate"), env).wait(timeout=120) == 0
    assert "alembic_version" in inspect(engine).get_table_names()
    engine.dispose()
