"""The one supervisor of the subprocesses the test tiers start: API servers, workers, bridges,
``nmes demo`` and the short-lived children a test kills on purpose.

Every process runs in its own process group (a uvicorn's or a worker's children go with it),
with its output in ``<log_dir>/<name>.log``; :meth:`Processes.stop_all` stops them in a safe
order (bridges with SIGINT so that they drain their uploads, then workers, then API servers
with SIGTERM), each escalated to SIGKILL after a grace period, so that no test leaves a
process behind. The root ``conftest`` gives a test one :class:`Processes` as the fixture
``processes``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import httpx

from tests.support import REPO_ROOT

STOP_ORDER = ("bridge", "worker", "api", "server", "backend", "demo")
"""Process name prefixes in the order :meth:`Processes.stop_all` stops them (others last)."""
KILL_WAIT_S = 10.0
"""How long a SIGKILLed process group may take to be reaped (s)."""


def nmes(*args: str) -> list[str]:
    """The command line of ``nmes ARGS`` with this interpreter."""
    return [sys.executable, "-m", "nmes_cli.main", *args]


def base_env(**extra: str) -> dict[str, str]:
    """This environment without any database, broker, data dir or secret of the developer's,
    plus ``extra``."""
    drop = ("DATABASE_URL", "REDIS_URL", "CELERY_BROKER_URL", "CELERY_RESULT_BACKEND",
            "NMES_ENV", "SECRET_KEY", "NMES_DATA_DIR")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(PYTHONUNBUFFERED="1", **extra)
    return env


def signal_group(proc: subprocess.Popen[bytes], sig: int) -> None:
    """Send ``sig`` to the process group of ``proc`` (nothing if it is gone)."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


def kill_process(proc: subprocess.Popen[bytes]) -> int:
    """SIGKILL the process group of ``proc`` (a crash: no clean-up); its exit code."""
    signal_group(proc, signal.SIGKILL)
    return proc.wait(timeout=KILL_WAIT_S)


def stop_process(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM,
                 timeout_s: float = 20.0) -> int:
    """``sig`` to the process group of ``proc``, SIGKILL if it has not ended after
    ``timeout_s``; its exit code (negative: the signal that ended it)."""
    if proc.poll() is not None:
        return proc.returncode
    signal_group(proc, sig)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return kill_process(proc)


def default_stop_signal(name: str) -> int:
    """SIGINT for a bridge (Ctrl-C: it finishes the run's report and drains its journal),
    SIGTERM for everything else."""
    return signal.SIGINT if name.startswith("bridge") else signal.SIGTERM


@dataclass
class Processes:
    """Named subprocesses of one test (or one module's stack), with their logs in ``log_dir``.

    A name started again (a backend brought back after a crash) appends to the same log.
    """

    log_dir: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def start(self, name: str, argv: list[str], env: Mapping[str, str] | None = None, *,
              cwd: Path = REPO_ROOT, preexec_fn: Callable[[], object] | None = None
              ) -> subprocess.Popen[bytes]:
        """Start ``argv`` in its own process group, output to ``<log_dir>/<name>.log``.

        ``env``: the whole environment (default: this process's); ``preexec_fn`` runs in the
        child before ``argv`` (e.g. to ignore SIGINT as a shell's background job does).
        """
        self.log_dir.mkdir(parents=True, exist_ok=True)
        with open(self.log_path(name), "ab") as log:
            proc = subprocess.Popen(argv, cwd=cwd, env=dict(env) if env is not None else None,
                                    stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True,
                                    preexec_fn=preexec_fn)
        self.procs[name] = proc
        return proc

    def __getitem__(self, name: str) -> subprocess.Popen[bytes]:
        return self.procs[name]

    def log_path(self, name: str) -> Path:
        """The log file of process ``name``."""
        return self.log_dir / f"{name}.log"

    def log(self, name: str) -> str:
        """What process ``name`` wrote so far."""
        path = self.log_path(name)
        return path.read_text(errors="replace") if path.exists() else ""

    def logs(self, tail_chars: int = 3000) -> str:
        """The end of every log, for failure messages."""
        return "\n".join(f"--- {n}\n{self.log(n)[-tail_chars:]}" for n in self.procs)

    def alive(self, name: str) -> bool:
        """Whether process ``name`` was started and has not ended."""
        proc = self.procs.get(name)
        return proc is not None and proc.poll() is None

    def wait_http(self, name: str, url: str, timeout_s: float = 90.0) -> None:
        """Until ``url`` answers 200, failing early (AssertionError) if ``name`` ended."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.procs[name].poll() is not None:
                raise AssertionError(f"{name} ended at start\n{self.logs()}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(url, timeout=2.0).status_code == 200:
                    return
            time.sleep(0.2)
        raise AssertionError(f"{url} did not answer in {timeout_s:g} s\n{self.logs()}")

    def wait_log(self, name: str, needle: str, timeout_s: float = 60.0) -> str:
        """Until ``needle`` appears in the log of ``name``; the log then (AssertionError if
        the process ends or the time runs out first)."""
        deadline = time.monotonic() + timeout_s
        while True:
            text = self.log(name)
            if needle in text:
                return text
            if self.procs[name].poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"{needle!r} not in the log of {name}\n{self.logs()}")
            time.sleep(0.2)

    def kill(self, name: str) -> int:
        """SIGKILL process ``name`` and its group (a crash); its exit code."""
        return kill_process(self.procs[name])

    def stop(self, name: str, sig: int | None = None, timeout_s: float = 20.0) -> int:
        """Stop process ``name`` (``sig``, default :func:`default_stop_signal`), SIGKILL after
        ``timeout_s``; its exit code."""
        return stop_process(self.procs[name], default_stop_signal(name) if sig is None else sig,
                            timeout_s)

    def stop_all(self, timeout_s: float = 20.0) -> None:
        """Stop every process still running, in :data:`STOP_ORDER`."""
        order = sorted(self.procs, key=lambda n: next(
            (i for i, p in enumerate(STOP_ORDER) if n.startswith(p)), len(STOP_ORDER)))
        for name in order:
            self.stop(name, timeout_s=timeout_s)

    def __enter__(self) -> Processes:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop_all()
