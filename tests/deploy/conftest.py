"""Fixtures of the deployment tests: real ``nmes`` processes (demo, serve, worker, bridge).

Processes run under :class:`tests.support.processes.Processes` (the fixture ``processes``):
own process group, output in a log file under the test's tmp dir, stopped in a safe order at
the end (bridge, workers, API); :func:`~tests.support.processes.nmes` and
:func:`~tests.support.processes.base_env` give their command lines and environments. The
PostgreSQL + Redis tests (marked ``postgres``) need ``NMES_TEST_DATABASE_URL``; Redis is
``NMES_TEST_REDIS_URL`` (default 127.0.0.1:6379), database 9, so they never touch the keys of
the other tiers.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import pytest
from sqlalchemy.engine import make_url

from tests.support import PG_ENV, pg_database

REDIS_ENV = "NMES_TEST_REDIS_URL"
REDIS_DB = 9


@pytest.fixture
def pg_url(worker_id: str) -> Iterator[str]:
    """A fresh, empty PostgreSQL database (dropped at the end)."""
    name = f"nmes_deploy_{worker_id}_{os.getpid()}_{uuid.uuid4().hex[:6]}"
    with pg_database(os.environ[PG_ENV], name) as url:
        yield url


@pytest.fixture
def redis_url() -> str:
    """Database 9 of the test Redis server (which must answer)."""
    import redis

    base = make_url(os.environ.get(REDIS_ENV) or "redis://127.0.0.1:6379/0")
    url = base.set(database=str(REDIS_DB)).render_as_string(hide_password=False)
    redis.Redis.from_url(url, socket_connect_timeout=2).ping()
    return url
