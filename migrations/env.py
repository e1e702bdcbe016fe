"""Alembic environment: one metadata (backend.models), batch mode on SQLite."""

from __future__ import annotations

from alembic import context
from sqlalchemy import Connection

from backend.db import is_sqlite, make_engine, normalise_url
from backend.models import Base

config = context.config
target_metadata = Base.metadata


def _url() -> str:
    url = context.get_x_argument(as_dictionary=True).get("url") or \
        config.get_main_option("sqlalchemy.url")
    if not url:
        from backend.settings import Settings

        url = Settings().database_url
    return normalise_url(url)


def _configure(connection: Connection | None, url: str) -> None:
    context.configure(
        connection=connection, url=None if connection is not None else url,
        target_metadata=target_metadata, render_as_batch=is_sqlite(url), compare_type=True,
        compare_server_default=True,
    )


def run_migrations_offline() -> None:
    """Emit SQL without a database."""
    _configure(None, _url())
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    """Migrate the database of the configured URL (or a connection passed in attributes)."""
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection, str(connection.engine.url))
        with context.begin_transaction():
            context.run_migrations()
        return
    url = _url()
    engine = make_engine(url)
    with engine.connect() as conn:
        _configure(conn, url)
        with context.begin_transaction():
            context.run_migrations()
    engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
