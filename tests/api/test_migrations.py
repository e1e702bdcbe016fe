"""Alembic: upgrade head from empty matches the models; downgrade to base and up again."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect

from backend.db import is_sqlite, make_engine
from backend.models import Base
from tests.support import PG_ENV, alembic_config, fresh_database


@pytest.fixture
def empty_url(tmp_path: Path, worker_id: str) -> Iterator[str]:
    """An empty database (SQLite file, or a fresh PostgreSQL database)."""
    with fresh_database(tmp_path / "mig.sqlite3", f"nmes_mig_{worker_id}_{os.getpid()}") as url:
        yield url


def diff(url: str) -> list[object]:
    engine = make_engine(url)
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={
            "compare_type": True, "compare_server_default": True,
            "render_as_batch": is_sqlite(url)})
        result = list(compare_metadata(ctx, Base.metadata))
    engine.dispose()
    return result


def tables(url: str) -> set[str]:
    engine = make_engine(url)
    names = set(inspect(engine).get_table_names()) - {"alembic_version"}
    engine.dispose()
    return names


def test_upgrade_matches_models_and_round_trips(empty_url: str) -> None:
    cfg = alembic_config(empty_url)
    command.upgrade(cfg, "head")
    assert diff(empty_url) == []
    assert tables(empty_url) == set(Base.metadata.tables)
    command.downgrade(cfg, "base")
    assert tables(empty_url) == set()
    command.upgrade(cfg, "head")
    assert diff(empty_url) == []


@pytest.mark.postgres
def test_postgres_is_really_used() -> None:
    url = os.environ[PG_ENV]
    assert not is_sqlite(url)
