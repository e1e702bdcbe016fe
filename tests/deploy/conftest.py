"""Fixtures of the deployment tests: real ``nmes`` processes (demo, serve, worker, bridge).

Processes run in their own process group with their output in a log file under the test's
tmp dir; :class:`Processes` stops them in a safe order at the end (bridge, workers, API). The
PostgreSQL + Redis tests (marked ``postgres``) need ``NMES_TEST_DATABASE_URL``; Redis is
``NMES_TEST_REDIS_URL`` (default 127.0.0.1:6379), database 9, so they never touch the keys of
the other tiers.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
from sqlalchemy.engine import make_url

from tests.support import PG_ENV, REPO_ROOT, pg_database

REDIS_ENV = "NMES_TEST_REDIS_URL"
REDIS_DB = 9
STOP_ORDER = ("bridge", "worker", "api")
"""Process name prefixes in the order they are stopped."""


def nmes(*args: str) -> list[str]:
    """The command line of ``nmes ARGS`` with this interpreter."""
    return [sys.executable, "-m", "nmes_cli.main", *args]


def base_env(**extra: str) -> dict[str, str]:
    """This environment without any database or broker of the developer's, plus ``extra``."""
    drop = ("DATABASE_URL", "REDIS_URL", "CELERY_BROKER_URL", "CELERY_RESULT_BACKEND",
            "NMES_ENV", "SECRET_KEY", "NMES_DATA_DIR")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(PYTHONUNBUFFERED="1", **extra)
    return env


@dataclass
class Processes:
    """Named subprocesses of one test, with their logs."""

    tmp: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def start(self, name: str, argv: list[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
        """Start ``argv`` in its own process group, output to ``<tmp>/<name>.log``."""
        with open(self.tmp / f"{name}.log", "ab") as log:
            proc = subprocess.Popen(argv, cwd=REPO_ROOT, env=env, stdin=subprocess.DEVNULL,
                                    stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        """What a process wrote so far."""
        path = self.tmp / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def logs(self) -> str:
        """The end of every log, for failure messages."""
        return "\n".join(f"--- {n}\n{self.log(n)[-3000:]}" for n in self.procs)

    def wait_http(self, name: str, url: str, timeout_s: float = 90.0) -> None:
        """Until ``url`` answers 200, failing early if process ``name`` died."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.procs[name].poll() is not None:
                raise AssertionError(f"{name} ended at start\n{self.logs()}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(url, timeout=2.0).status_code == 200:
                    return
            time.sleep(0.2)
        raise AssertionError(f"{url} did not answer in {timeout_s:g} s\n{self.logs()}")

    def wait_log(self, name: str, needle: str, timeout_s: float = 60.0) -> None:
        """Until ``needle`` appears in the log of ``name``."""
        deadline = time.monotonic() + timeout_s
        while needle not in self.log(name):
            if self.procs[name].poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"{needle!r} not in the log of {name}\n{self.logs()}")
            time.sleep(0.2)

    def stop_all(self, timeout_s: float = 20.0) -> None:
        """Bridges (SIGINT), workers (SIGTERM), API processes (SIGTERM); then SIGKILL."""
        order = sorted(self.procs, key=lambda n: next(
            (i for i, p in enumerate(STOP_ORDER) if n.startswith(p)), len(STOP_ORDER)))
        for name in order:
            proc = self.procs[name]
            if proc.poll() is not None:
                continue
            sig = signal.SIGINT if name.startswith("bridge") else signal.SIGTERM
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, sig)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    """Subprocesses stopped at the end of the test."""
    procs = Processes(tmp_path)
    try:
        yield procs
    finally:
        procs.stop_all()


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
