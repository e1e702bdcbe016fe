"""docker-compose.yml against the code: no Docker engine runs here, so the file is parsed and
every service is checked against what the app reads and the commands it has.

- every variable set in an app container is one the app reads (pydantic settings aliases of
  the API and the workers, and the names read from ``os.environ`` in the code);
- every command is an ``nmes`` subcommand that parses with the real argument parser;
- the services are wired as production needs them: one-shot migration first, API with
  ``--no-migrate``, Redis and PostgreSQL URLs that name the services, a required secret,
  healthchecks, named volumes for the data;
- the image builds from this repository (the Dockerfile's sources exist, torch is the pinned
  CPU build, installed first), and every ``${VAR}`` is documented in docs/deploy.md.
"""

from __future__ import annotations

import argparse
import ast
import os
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml
from sqlalchemy.engine import make_url

from backend.settings import Settings
from nmes_cli.main import build_parser
from tests.support import REPO_ROOT
from workers.config import WorkerSettings

COMPOSE = REPO_ROOT / "docker-compose.yml"
DOCKERFILE = REPO_ROOT / "Dockerfile"
DEPLOY_DOC = REPO_ROOT / "docs" / "deploy.md"
APP_SERVICES = ("migrate", "api", "worker", "bridge")
EXPECTED = {"postgres", "redis", *APP_SERVICES}
POSTGRES_IMAGE_ENV = {"POSTGRES_USER", "POSTGRES_PASSWORD", "POSTGRES_DB", "PGDATA"}
INTERPOLATION = re.compile(r"\$\{([A-Z0-9_]+)(?:(:?[-?])([^}]*))?\}")
ENV_FOR_TEST = {"SECRET_KEY": "s" * 32, "POSTGRES_PASSWORD": "pg-password"}


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    """The parsed file (YAML merge keys resolved)."""
    data: dict[str, Any] = yaml.safe_load(COMPOSE.read_text())
    return data


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's ``${VAR}``, ``${VAR:-default}``, ``${VAR:?error}`` and ``$$``."""
    def one(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3) or ""
        if env.get(name):
            return env[name]
        if op and op.endswith("?"):
            raise KeyError(f"{name} is required: {arg}")
        return arg if op else ""

    return INTERPOLATION.sub(one, value).replace("$$", "$")


def env_names_read_by_code() -> set[str]:
    """Names the code reads with ``os.environ.get/[...]`` or ``os.getenv`` (AST of the packages)."""
    names: set[str] = set()
    for package in ("backend", "workers", "bridge", "nmes_cli", "nmes"):
        for path in (REPO_ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                key = None
                if isinstance(node, ast.Call) and node.args and isinstance(node.func,
                                                                           ast.Attribute):
                    target = ast.unparse(node.func)
                    if target in ("os.environ.get", "os.getenv"):
                        key = node.args[0]
                elif isinstance(node, ast.Subscript) and ast.unparse(node.value) == "os.environ":
                    key = node.slice
                if isinstance(key, ast.Constant) and isinstance(key.value, str):
                    names.add(key.value)
                elif isinstance(key, ast.Name):  # a module constant such as LOG_FORMAT_ENV
                    names.add(f"<{key.id}>")
    return names


def known_env_names() -> set[str]:
    """Every environment variable the app reads."""
    from backend import logs

    names = {f.alias for cls in (Settings, WorkerSettings)
             for f in cls.model_fields.values() if f.alias}
    names |= set(logs.ENV_NAMES)
    names |= {n for n in env_names_read_by_code() if not n.startswith("<")}
    return names


@pytest.mark.slow
def test_the_known_names_come_from_the_code() -> None:
    names = known_env_names()
    # a sample of each source, so that the checks below compare against something real
    assert {"DATABASE_URL", "REDIS_URL", "SECRET_KEY", "NMES_ENV"} <= names      # Settings
    assert {"NMES_QUEUE", "NMES_TRAINING_CONFIG"} <= names                     # workers
    assert {"NMES_LOG_FORMAT", "NMES_DEVICE_TOKEN", "NMES_ADMIN_PASSWORD"} <= names
    assert "NMES_NOT_A_SETTING" not in names


def test_the_services_are_the_production_stack(compose: dict[str, Any]) -> None:
    assert set(compose["services"]) == EXPECTED
    assert "bridge" in compose["services"]["bridge"].get("profiles", [])


# the API's container in the fast tier, the others with the slow tests
@pytest.mark.parametrize("name", [pytest.param(name, marks=[] if name == "api" else
                                               pytest.mark.slow) for name in APP_SERVICES])
@pytest.mark.slow
def test_every_variable_set_in_an_app_container_is_read_by_the_app(
        compose: dict[str, Any], name: str) -> None:
    env = compose["services"][name].get("environment") or {}
    assert isinstance(env, dict), "use the mapping form of environment"
    unknown = sorted(set(env) - known_env_names())
    assert not unknown, f"{name} sets variables the app never reads: {unknown}"


def test_the_postgres_container_gets_its_image_variables_only(compose: dict[str, Any]) -> None:
    env = compose["services"]["postgres"]["environment"]
    assert set(env) <= POSTGRES_IMAGE_ENV


def _parse(service: dict[str, Any]) -> argparse.Namespace:
    command = [interpolate(str(a), ENV_FOR_TEST) for a in service["command"]]
    assert command[0] == "nmes", command
    try:
        return build_parser().parse_args(command[1:])
    except SystemExit as exc:
        raise AssertionError(f"nmes does not accept {command}") from exc


@pytest.mark.parametrize("name", APP_SERVICES)
def test_every_command_is_an_nmes_command_that_parses(compose: dict[str, Any],
                                                      name: str) -> None:
    args = _parse(compose["services"][name])
    assert args.command == {"migrate": "migrate", "api": "serve", "worker": "worker",
                            "bridge": "bridge"}[name]


def test_migrations_run_once_before_the_api_and_workers(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert services["migrate"]["restart"] == "no"
    assert services["migrate"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    for name in ("api", "worker"):
        deps = services[name]["depends_on"]
        assert deps["migrate"]["condition"] == "service_completed_successfully"
        assert deps["redis"]["condition"] == "service_healthy"
    api = _parse(services["api"])
    assert api.no_migrate and api.host == "0.0.0.0" and api.workers >= 2


def test_urls_name_the_services_and_production_needs_a_secret(compose: dict[str, Any]) -> None:
    services = compose["services"]
    pg_env = services["postgres"]["environment"]
    for name in ("migrate", "api", "worker"):
        env = services[name]["environment"]
        assert env["NMES_ENV"] == "production"
        assert re.fullmatch(r"\$\{SECRET_KEY:\?[^}]+\}", env["SECRET_KEY"]), \
            "SECRET_KEY must be required, with no default"
        db = make_url(interpolate(env["DATABASE_URL"], ENV_FOR_TEST))
        assert db.get_backend_name() == "postgresql" and db.host == "postgres"
        assert (db.username, db.database) == (pg_env["POSTGRES_USER"], pg_env["POSTGRES_DB"])
        assert db.password == interpolate(pg_env["POSTGRES_PASSWORD"], ENV_FOR_TEST)
        redis = make_url(env["REDIS_URL"])
        assert (redis.drivername, redis.host, redis.port) == ("redis", "redis", 6379)
        settings = WorkerSettings.model_validate({k: interpolate(str(v), ENV_FOR_TEST)
                                                  for k, v in env.items()})
        assert settings.env == "production" and not settings.embedded_broker
    with pytest.raises(KeyError, match="SECRET_KEY"):
        interpolate(services["api"]["environment"]["SECRET_KEY"], {})
    bridge = _parse(services["bridge"])
    assert bridge.backend == "http://api:8000" and bridge.simulated in ("sci", "healthy")
    assert "NMES_DEVICE_TOKEN" in services["bridge"]["environment"]


def test_healthchecks_and_data_volumes(compose: dict[str, Any]) -> None:
    services = compose["services"]
    for name in ("postgres", "redis", "api", "worker"):
        assert services[name]["healthcheck"]["test"], name
    api_check = " ".join(services["api"]["healthcheck"]["test"])
    assert "/readyz" in api_check and f":{_parse(services['api']).port}/" in api_check
    declared = set(compose["volumes"])
    mounts = {name: [str(v).split(":") for v in s.get("volumes", [])]
              for name, s in services.items()}
    for name, volumes in mounts.items():
        for vol in volumes:
            assert vol[0] in declared, f"{name} mounts {vol[0]}, not a named volume"
    assert ["pg-data", "/var/lib/postgresql/data"] in mounts["postgres"]
    assert ["redis-data", "/data"] in mounts["redis"]
    data_dir = services["api"]["environment"]["NMES_DATA_DIR"]
    assert any(v[1] == data_dir for v in mounts["api"])
    journal = Path(_parse(services["bridge"]).journal).parent.as_posix()
    assert any(v[1] == journal for v in mounts["bridge"])


def test_the_image_builds_from_this_repository(compose: dict[str, Any]) -> None:
    for name in APP_SERVICES:
        assert compose["services"][name]["build"] == "."
    text = DOCKERFILE.read_text()
    for line in text.splitlines():
        if line.startswith("COPY "):
            for src in line.split()[1:-1]:
                assert (REPO_ROOT / src).exists(), f"Dockerfile copies a missing {src}"
    torch = text.index('"torch==2.13.0"')
    assert "download.pytorch.org/whl/cpu" in text[text.rfind("\n", 0, torch):torch]
    assert torch < text.index("pip install -e .")
    assert "USER nmes" in text


def test_every_interpolated_variable_is_documented() -> None:
    used = set(INTERPOLATION.findall(COMPOSE.read_text()))
    documented = DEPLOY_DOC.read_text()
    missing = sorted(name for name, _, _ in used if f"`{name}`" not in documented)
    assert not missing, f"docs/deploy.md does not explain {missing}"


@pytest.mark.skipif(shutil.which("docker") is None or subprocess.run(
    ["docker", "compose", "version"], capture_output=True).returncode != 0,
    reason="needs the docker compose plugin")
def test_docker_compose_itself_accepts_the_file() -> None:
    result = subprocess.run(["docker", "compose", "-f", str(COMPOSE), "config", "-q"],
                            env={**os.environ, **ENV_FOR_TEST}, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
