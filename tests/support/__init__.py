"""Helpers shared by the test tiers: test databases, migrations, free ports.

Plain functions (no fixtures), imported by the tiers' conftest modules and tests;
:mod:`tests.support.processes` supervises their subprocesses.
:func:`alembic_config` is the one ``nmes migrate`` uses, so the tests migrate as it does.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from nmes_cli.demo_cmd import free_port as free_port  # re-exported for the tiers
from nmes_cli.serve_cmd import alembic_config as alembic_config  # re-exported for the tiers
from nmes_cli.throwaway_db import create_pg_database as create_pg_database  # for the tiers
from nmes_cli.throwaway_db import drop_pg_database as drop_pg_database

REPO_ROOT = Path(__file__).resolve().parents[2]
PG_ENV = "NMES_TEST_DATABASE_URL"
"""The PostgreSQL server of the tests (any database on it); tests marked ``postgres`` need it."""


@contextmanager
def pg_database(base: str, name: str) -> Iterator[str]:
    """The URL of a fresh database ``name`` on the server of ``base``, dropped at the end."""
    url = create_pg_database(base, name)
    try:
        yield url
    finally:
        drop_pg_database(base, name)


@contextmanager
def fresh_database(sqlite_path: Path, pg_name: str) -> Iterator[str]:
    """An empty database: the SQLite file ``sqlite_path``, or with :data:`PG_ENV` set a fresh
    PostgreSQL database ``pg_name`` (dropped at the end)."""
    base = os.environ.get(PG_ENV)
    if not base:
        yield f"sqlite:///{sqlite_path}"
        return
    with pg_database(base, pg_name) as url:
        yield url
