"""Engine and sessions: SQLite (foreign keys on per connection, WAL) or PostgreSQL (psycopg 3)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from backend.errors import NotFoundError

T = TypeVar("T")


def normalise_url(url: str) -> str:
    """Use the psycopg 3 driver for plain ``postgresql://`` URLs."""
    if url.startswith("postgresql://") or url.startswith("postgres://"):
        return "postgresql+psycopg://" + url.split("://", 1)[1]
    return url


def is_sqlite(url: str) -> bool:
    """Whether the URL names an SQLite database."""
    return make_url(normalise_url(url)).get_backend_name() == "sqlite"


def _sqlite_on_connect(dbapi_conn: Any, _record: Any) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.close()


POOL_ARGS = ("pool_size", "max_overflow", "pool_timeout")


def make_engine(url: str, **kwargs: Any) -> Engine:
    """Create the engine for ``url``; creates the folder of an SQLite file.

    ``pool_size``, ``max_overflow`` and ``pool_timeout`` (s) size the connection pool (an API
    process passes its settings, see :mod:`backend.admission`); they are ignored for an
    in-memory SQLite database (one connection per thread).
    """
    url = normalise_url(url)
    if is_sqlite(url):
        db_path = make_url(url).database
        if db_path and db_path != ":memory:":
            Path(db_path).parent.mkdir(parents=True, exist_ok=True)
        else:
            kwargs = {k: v for k, v in kwargs.items() if k not in POOL_ARGS}
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30},
                               **kwargs)
        event.listen(engine, "connect", _sqlite_on_connect)
        return engine
    kwargs.setdefault("pool_size", 10)
    kwargs.setdefault("max_overflow", 20)
    kwargs.setdefault("pool_pre_ping", True)
    return create_engine(url, **kwargs)


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """Sessions that keep loaded objects usable after commit."""
    return sessionmaker(bind=engine, expire_on_commit=False)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session that commits on success and rolls back on error (for scripts and tasks)."""
    db = factory()
    try:
        yield db
        db.commit()
    except BaseException:
        db.rollback()
        raise
    finally:
        db.close()


def lock_for_write(db: Session) -> None:
    """Make the session's transaction a write transaction now, so later reads see what the
    write will depend on.

    SQLite (pysqlite's legacy transactions) runs reads outside any transaction until the first
    write: a check read before that write can be stale. ``BEGIN IMMEDIATE`` takes the database's
    write lock first (waiting up to the busy timeout). A transaction that has already written
    holds that lock. PostgreSQL needs nothing here: callers lock rows (``SELECT ... FOR
    UPDATE``).
    """
    conn = db.connection()
    if conn.dialect.name != "sqlite":
        return
    dbapi = conn.connection.dbapi_connection
    if dbapi is not None and not dbapi.in_transaction:
        conn.exec_driver_sql("BEGIN IMMEDIATE")


def get_or_404(db: Session, model: type[T], ident: int, what: str) -> T:
    """The row of ``model`` with primary key ``ident``.

    Raises
    ------
    NotFoundError
        "``what`` ``ident`` does not exist" (a 404) if there is no such row.
    """
    row = db.get(model, ident)
    if row is None:
        raise NotFoundError(f"{what} {ident} does not exist")
    return row
