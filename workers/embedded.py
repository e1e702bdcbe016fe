"""A worker process started next to ``nmes serve`` or ``nmes demo`` (the embedded default).

With no broker configured, the API queues jobs in the filesystem broker under the data dir;
this starts one ``nmes worker --pool solo`` subprocess that consumes them, with the same
environment, and stops it (warm shutdown, then kill) when the block ends::

    with embedded_worker():
        uvicorn.run(...)
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

STOP_TIMEOUT_S = 15.0


def worker_command(*, pool: str = "solo", loglevel: str = "info",
                   hostname: str | None = None) -> list[str]:
    """The command line of a worker process using this interpreter."""
    cmd = [sys.executable, "-m", "nmes_cli.main", "worker", "--pool", pool,
           "--loglevel", loglevel]
    if hostname:
        cmd += ["--hostname", hostname]
    return cmd


def start_worker(env: Mapping[str, str] | None = None, *, pool: str = "solo",
                 loglevel: str = "info", hostname: str | None = None,
                 log_path: str | None = None) -> subprocess.Popen[bytes]:
    """Start a worker subprocess with ``env`` added to this process's environment."""
    full = {**os.environ, **(env or {})}
    out = open(log_path, "ab") if log_path else None  # noqa: SIM115 - the child owns it
    try:
        return subprocess.Popen(worker_command(pool=pool, loglevel=loglevel,
                                               hostname=hostname),
                                env=full, stdout=out or subprocess.DEVNULL,
                                stderr=subprocess.STDOUT, start_new_session=True)
    finally:
        if out is not None:
            out.close()


def stop_worker(proc: subprocess.Popen[bytes], timeout_s: float = STOP_TIMEOUT_S) -> int:
    """Warm shutdown (SIGTERM: the running job finishes or is requeued), then SIGKILL."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


@contextmanager
def embedded_worker(env: Mapping[str, str] | None = None, *, log_path: str | None = None
                    ) -> Iterator[subprocess.Popen[bytes]]:
    """A worker subprocess for the duration of the block."""
    proc = start_worker(env, log_path=log_path)
    try:
        yield proc
    finally:
        stop_worker(proc)
