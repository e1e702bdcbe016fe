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


# every migration down and up again; the API tests' database is built by alembic upgrade head
@pytest.mark.slow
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


@pytest.mark.slow  # migrates a database step by step
def test_0006_rekeys_an_intact_unkeyed_audit_chain(empty_url: str, tmp_path: Path) -> None:
    import datetime as dt
    import hashlib
    import json

    from sqlalchemy.orm import sessionmaker

    from backend import audit
    from backend.models import AuditEntry, AuditHead
    from backend.settings import Settings

    cfg = alembic_config(empty_url)
    command.upgrade(cfg, "0005")
    engine = make_engine(empty_url)
    prev = audit.GENESIS_HASH
    with engine.begin() as conn:  # an old, unkeyed chain of three entries
        for i in (1, 2, 3):
            row = {"id": i, "at": dt.datetime(2026, 1, i, tzinfo=dt.UTC), "actor_kind": "user",
                   "actor_id": 1, "actor_name": "clin", "action": "read", "resource": "patient",
                   "resource_id": "1", "patient_id": 1, "ip": "10.0.0.1", "detail": {"n": i}}
            canonical = json.dumps(audit._content(row), sort_keys=True, separators=(",", ":"),
                                   default=str)
            digest = hashlib.sha256((prev + canonical).encode()).hexdigest()
            conn.execute(AuditEntry.__table__.insert().values(**row, prev_hash=prev,
                                                              hash=digest))
            prev = digest
        conn.execute(AuditHead.__table__.update().values(last_id=3, last_hash=prev))
    command.upgrade(cfg, "head")
    settings = Settings(DATABASE_URL=empty_url, NMES_DATA_DIR=str(tmp_path))
    factory = sessionmaker(engine)
    audit.install(factory, settings)
    with factory() as db:
        result = audit.verify_chain(db)
        assert result["ok"] is True and result["n_entries"] == 3, result
    command.downgrade(cfg, "0005")  # back to the unkeyed chain
    with engine.begin() as conn:  # a broken old chain is not re-keyed (it would hide it)
        conn.execute(AuditEntry.__table__.update().where(AuditEntry.id == 2)
                     .values(ip="10.6.6.6"))
    with pytest.raises(RuntimeError, match="audit entry 2"):
        command.upgrade(cfg, "head")
    engine.dispose()
