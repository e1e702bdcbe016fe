"""The integration tests' stacks: a database, a broker and real worker processes.

Two stacks: ``embedded`` (SQLite file + Celery's filesystem broker, the default with nothing
configured) and ``pg_redis`` (PostgreSQL from ``NMES_TEST_DATABASE_URL`` + Redis db 7 on
127.0.0.1, or ``NMES_TEST_REDIS_URL``, marked ``postgres``); ``pg_rabbitmq`` (RabbitMQ from
``NMES_TEST_RABBITMQ_URL`` instead of Redis) for the tests that name it. Each test gets a
fresh database at ``alembic upgrade head``, a queue name of its own (so tests on the shared
Redis db never see each other's messages), and workers started as subprocesses (``nmes worker
--pool solo``) that are stopped at the end.
Models are trained with a small identification configuration to keep the tier quick; the
production path uses ``"default"``. The fixtures ``stack`` and ``embedded`` (the folder's
``conftest``) build them with :func:`make_stack`; tests import :class:`Stack` and the helpers
from here.
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from alembic import command
from sqlalchemy.orm import Session, sessionmaker

from backend.db import make_engine, make_sessionmaker
from backend.models import Job
from tests.support import PG_ENV, alembic_config, create_pg_database, drop_pg_database
from tests.support.processes import kill_process
from workers import app as worker_app
from workers import db as worker_db
from workers.config import WorkerSettings
from workers.embedded import start_worker, stop_worker

REDIS_TEST_URL = os.environ.get("NMES_TEST_REDIS_URL", "redis://127.0.0.1:6379/7")
"""The Redis of the ``pg_redis`` stack (db 7 unless ``NMES_TEST_REDIS_URL`` says otherwise)."""
RABBITMQ_TEST_URL = os.environ.get("NMES_TEST_RABBITMQ_URL",
                                   "amqp://guest:guest@127.0.0.1:5672//")
"""The RabbitMQ of the ``pg_rabbitmq`` stack (used by the tests that name it)."""
FINAL = ("succeeded", "failed", "cancelled")
FAST_CONFIG = {"name": "test-fast", "hidden_units": 8, "max_epochs": 5, "lbfgs_iter": 10}
"""A small one-step network: trains in seconds; enough to exercise the path."""


@dataclass
class Stack:
    """A database, a broker, the settings of workers and of this process, started workers."""

    name: str
    database_url: str
    env: dict[str, str]
    tmp: Path
    factory: sessionmaker[Session]
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def start_worker(self, name: str = "w") -> subprocess.Popen[bytes]:
        """A worker subprocess (solo pool) on this stack."""
        proc = start_worker(self.env, pool="solo", hostname=f"{name}-{uuid.uuid4().hex[:6]}@%h",
                            log_path=str(self.tmp / f"worker-{name}.log"))
        self.procs.append(proc)
        return proc

    def kill(self, proc: subprocess.Popen[bytes]) -> None:
        """SIGKILL a worker (its whole process group), as a crash would."""
        kill_process(proc)

    def logs(self) -> str:
        """Every worker log, for failure messages."""
        return "\n".join(p.read_text(errors="replace")[-4000:]
                         for p in sorted(self.tmp.glob("worker-*.log")))

    def job(self, job_id: int) -> Job:
        """A fresh read of a job row."""
        with self.factory() as db:
            job = db.get(Job, job_id)
            assert job is not None
            db.expunge(job)
            return job

    def wait(self, job_id: int, *, until: Callable[[Job], bool] | None = None,
             timeout_s: float = 240.0, seen: list[tuple[str, str]] | None = None) -> Job:
        """Poll a job until ``until`` holds (default: a final state); record what was seen."""
        until = until or (lambda j: j.state in FINAL)
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if seen is not None:
                point = (job.state, str(job.progress.get("phase")))
                if not seen or seen[-1] != point:
                    seen.append(point)
            if until(job):
                return job
            if time.monotonic() > deadline:
                raise AssertionError(f"job {job_id} is {job.state} ({job.progress}) after "
                                     f"{timeout_s:g} s\n{self.logs()}")
            time.sleep(0.2)


def _rabbitmq_cleanup(queue: str) -> None:
    import kombu

    with kombu.Connection(RABBITMQ_TEST_URL) as conn:
        conn.default_channel.queue_delete(queue)  # only this test's queue


def _redis_cleanup(queue: str) -> None:
    import redis

    client = redis.Redis.from_url(REDIS_TEST_URL)
    # only this test's keys: its queue (priority sub-queues) and bindings, never a flush
    keys = [k for pattern in (f"{queue}*", f"_kombu.binding.{queue}",
                              f"_kombu.binding_permanent.{queue}")
            for k in client.scan_iter(match=pattern)]
    if keys:
        client.delete(*keys)
    client.close()


STACKS = [
    pytest.param("embedded", id="embedded"),
    pytest.param("pg_redis", id="pg_redis", marks=pytest.mark.postgres),
]


def copy_sqlite(source: Path, target: Path) -> None:
    """Copy the SQLite database ``source`` to ``target`` (SQLite's backup: WAL included)."""
    with sqlite3.connect(source) as src, sqlite3.connect(target) as dst:
        src.backup(dst)
    dst.close()
    src.close()


def make_stack(name: str, tmp: Path, worker_id: str, extra_env: dict[str, str] | None = None,
               *, template: Path | None = None) -> Iterator[Stack]:
    """Build a stack, configure this process for it, stop its workers afterwards.

    ``template``: for the embedded stack, a SQLite database at head to start from (a copy of
    it: a module's seeded database is built once, each test changes its own copy).
    """
    queue = f"nmes-test-{uuid.uuid4().hex[:10]}"
    pg_name = f"nmes_int_{worker_id}_{os.getpid()}_{uuid.uuid4().hex[:6]}"
    base_pg = os.environ.get(PG_ENV, "")
    if name == "embedded":
        url = f"sqlite:///{tmp / 'nmes.sqlite3'}"
        broker: dict[str, str] = {}
    else:
        url = create_pg_database(base_pg, pg_name)
        broker = {"CELERY_BROKER_URL": RABBITMQ_TEST_URL if name == "pg_rabbitmq"
                  else REDIS_TEST_URL}
    env = {"DATABASE_URL": url, "NMES_DATA_DIR": str(tmp / "data"), "NMES_QUEUE": queue,
           "NMES_JOB_LEASE_S": "4", "NMES_SWEEP_INTERVAL_S": "1",
           "NMES_PROGRESS_INTERVAL_S": "0.2", "NMES_TRAINING_CONFIG": json.dumps(FAST_CONFIG),
           "NMES_REQUEUE_AFTER_S": "600", "REDIS_URL": "", "CELERY_BROKER_URL": "",
           **broker, **(extra_env or {})}
    if template is not None and name == "embedded":
        copy_sqlite(template, tmp / "nmes.sqlite3")
    else:
        command.upgrade(alembic_config(url), "head")
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    worker_db.reset()
    worker_app.configure(WorkerSettings())
    engine = make_engine(url)
    stack = Stack(name, url, env, tmp, make_sessionmaker(engine))
    try:
        yield stack
    finally:
        for proc in stack.procs:
            stop_worker(proc, timeout_s=10)
        engine.dispose()
        worker_db.reset()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        # back to this process's settings, but with a data dir of this stack's: configuring
        # the filesystem broker creates its folders, and the default data dir is the
        # checkout's var/ (tests never write there)
        worker_app.configure(WorkerSettings(NMES_DATA_DIR=tmp / "data-after"))
        if name == "pg_redis":
            _redis_cleanup(queue)
        if name == "pg_rabbitmq":
            _rabbitmq_cleanup(queue)
        if name != "embedded":
            drop_pg_database(base_pg, pg_name)


def count(factory: sessionmaker[Session], stmt: Any) -> int:
    """``SELECT count(*)`` of a statement's rows."""
    from sqlalchemy import func, select

    with factory() as db:
        return int(db.scalar(select(func.count()).select_from(stmt.subquery())) or 0)
