"""Optional real-time scheduling of the bridge process (Linux ``SCHED_FIFO``).

On a loaded machine the kernel may wake a normal thread several milliseconds after its
deadline; a ``SCHED_FIFO`` thread preempts normal ones. That is not enough in a Python
process: the control thread needs the GIL at every tick, and a normal-priority thread of the
same process that holds it (the uploader encoding a chunk, a device reader) may be preempted by
the machine's other processes while it holds it, so the control thread waits as long as that
thread is off the CPU (priority inversion). Measured with a 200 Hz FIFO loop beside one
normal thread doing JSON work, 12 CPU-burning processes on 2 cores: lateness p99 37-39 ms,
max 56-63 ms; with that thread under ``SCHED_FIFO`` at a lower priority, p99 6-7 ms, max
8.5 ms; with a 1 ms switch interval besides, p99 3 ms (``nmes bench bridge`` measures the
bridge's own loop).

:func:`set_process_realtime` therefore puts the calling (control) thread at
:data:`CONTROL_PRIORITY` and every other thread of the process at :data:`HELPER_PRIORITY`:
a helper that holds the GIL is never preempted by a normal process, only by the control
thread, and gives the GIL up within one switch interval. The helpers only wait for I/O or for
work, so this costs the machine little. A thread the control thread creates later inherits
its priority and calls :func:`as_helper`. It needs root or ``CAP_SYS_NICE``; without them
nothing changes and the functions return False.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass

try:
    import resource
except ImportError:  # not on Windows
    resource = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

CONTROL_PRIORITY = 10
"""``SCHED_FIFO`` priority of the control thread."""
HELPER_PRIORITY = 5
"""``SCHED_FIFO`` priority of the bridge's other threads: below the control thread, above
every normal process."""
DEFAULT_PRIORITY = CONTROL_PRIORITY
SWITCH_INTERVAL_S = 0.001
"""The interpreter's switch interval in a real-time process: how long a helper may keep the
GIL once the control thread asks for it (Python's default is 5 ms)."""
_NORMAL_SWITCH_INTERVAL_S = sys.getswitchinterval()


def set_realtime(priority: int | None = DEFAULT_PRIORITY, *, thread_id: int = 0) -> bool:
    """Put a thread in ``SCHED_FIFO`` at ``priority`` (None: back to normal).

    ``thread_id``: the native id of the thread (0: the calling one). Returns True on
    success, False if the platform or the permissions do not allow it (or the thread is gone).
    """
    if not hasattr(os, "sched_setscheduler"):
        return False
    try:
        if priority is None:
            os.sched_setscheduler(thread_id, os.SCHED_OTHER, os.sched_param(0))
        else:
            os.sched_setscheduler(thread_id, os.SCHED_FIFO, os.sched_param(priority))
    except ProcessLookupError:  # the thread ended meanwhile
        return False
    except (OSError, ValueError) as exc:
        log.warning("real-time scheduling not available: %s", exc)
        return False
    return True


def is_realtime() -> bool:
    """True if the calling thread runs under ``SCHED_FIFO``."""
    return hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) == os.SCHED_FIFO


def _other_thread_ids() -> list[int]:
    me = threading.get_native_id()
    try:
        return [int(t) for t in os.listdir("/proc/self/task") if int(t) != me]
    except OSError:  # no /proc: the threads Python knows
        return [t.native_id for t in threading.enumerate()
                if t.native_id is not None and t.native_id != me]


def set_process_realtime() -> bool:
    """The calling thread at :data:`CONTROL_PRIORITY`, every other thread of the process at
    :data:`HELPER_PRIORITY`, and a 1 ms switch interval.

    Returns False (and changes nothing) if the system refuses ``SCHED_FIFO``.
    """
    if not set_realtime(CONTROL_PRIORITY):
        return False
    for thread_id in _other_thread_ids():
        set_realtime(HELPER_PRIORITY, thread_id=thread_id)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    return True


def clear_process_realtime() -> None:
    """Every thread of the process back to normal scheduling, the default switch interval."""
    for thread_id in [0, *_other_thread_ids()]:
        set_realtime(None, thread_id=thread_id)
    sys.setswitchinterval(_NORMAL_SWITCH_INTERVAL_S)


def as_helper() -> None:
    """In a thread that inherited the control thread's priority: drop to the helpers'."""
    if is_realtime():
        set_realtime(HELPER_PRIORITY)


@dataclass(frozen=True)
class ThreadCounters:
    """What the kernel counted for the calling thread, and the machine's steal time (Linux).

    The difference of two samples tells where a stalled control thread was: stolen by the
    hypervisor (the virtual CPU did not run: ``steal_s``, all CPUs), runnable but kept waiting
    by the guest's scheduler (``run_queue_wait_s``), faulting (``major_faults``), or none of
    these (blocked in the process: the GIL, a lock, I/O).
    """

    at_s: float = 0.0
    """``time.monotonic()`` of the sample."""
    major_faults: int = 0
    involuntary_switches: int = 0
    cpu_s: float = 0.0
    """CPU time of the thread (s)."""
    run_queue_wait_s: float = 0.0
    """Time the thread was runnable but not running (s)."""
    steal_s: float = 0.0
    """Time the hypervisor ran something else on the machine's virtual CPUs (s, all CPUs;
    10 ms resolution)."""

    def minus(self, start: ThreadCounters) -> CounterWindow:
        """The counts from ``start`` to this sample."""
        return CounterWindow(
            window_ms=round((self.at_s - start.at_s) * 1e3, 1),
            steal_ms=round((self.steal_s - start.steal_s) * 1e3, 1),
            run_queue_wait_ms=round((self.run_queue_wait_s - start.run_queue_wait_s) * 1e3, 3),
            cpu_ms=round((self.cpu_s - start.cpu_s) * 1e3, 3),
            major_faults=self.major_faults - start.major_faults,
            involuntary_switches=self.involuntary_switches - start.involuntary_switches)


@dataclass(frozen=True)
class CounterWindow:
    """:class:`ThreadCounters` from one sample to a later one (ms and counts)."""

    window_ms: float
    steal_ms: float
    run_queue_wait_ms: float
    cpu_ms: float
    major_faults: int
    involuntary_switches: int


class KernelProbe:
    """Samples :class:`ThreadCounters` of the thread that created it, cheaply: two ``pread``
    of files kept open and one ``getrusage`` (about 25 us), for a loop to take every fraction
    of a second, never per tick. Where a source is missing its counts stay 0; ``available``
    is False when there is none at all (not Linux).
    """

    def __init__(self) -> None:
        self._fds: dict[str, int] = {}
        for name, path in (("stat", "/proc/stat"), ("sched", "/proc/thread-self/schedstat")):
            with contextlib.suppress(OSError):
                self._fds[name] = os.open(path, os.O_RDONLY)
        self._rusage = getattr(resource, "RUSAGE_THREAD", None) if resource else None
        self._tick_s = 1.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 0.01
        self.available = bool(self._fds) or self._rusage is not None

    def sample(self) -> ThreadCounters:
        """The counters now."""
        at = time.monotonic()
        majflt = nivcsw = 0
        cpu_s = wait_s = steal_s = 0.0
        if self._rusage is not None:
            ru = resource.getrusage(self._rusage)
            majflt, nivcsw, cpu_s = ru.ru_majflt, ru.ru_nivcsw, ru.ru_utime + ru.ru_stime
        try:
            if "sched" in self._fds:
                run_ns, wait_ns, _ = os.pread(self._fds["sched"], 128, 0).split()
                cpu_s, wait_s = int(run_ns) / 1e9, int(wait_ns) / 1e9
            if "stat" in self._fds:
                cpu = os.pread(self._fds["stat"], 256, 0).split(b"\n", 1)[0].split()
                steal_s = int(cpu[8]) * self._tick_s  # "cpu user nice system idle ... steal"
        except (OSError, ValueError, IndexError):
            pass
        return ThreadCounters(at, majflt, nivcsw, cpu_s, wait_s, steal_s)

    def close(self) -> None:
        """Close the files."""
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()
