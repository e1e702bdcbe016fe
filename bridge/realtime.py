"""Optional real-time scheduling of the control thread (Linux ``SCHED_FIFO``).

On a loaded machine the kernel may wake a normal thread several milliseconds after its
deadline; a ``SCHED_FIFO`` thread preempts normal ones. The policy applies to the calling
thread (and threads it creates afterwards), so call :func:`set_realtime` from the control
thread after the helper threads have started. It needs root or ``CAP_SYS_NICE``; without
them it returns False and nothing changes. The runner always sleeps to its next deadline, so a
FIFO control thread uses a few percent of one core.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)

DEFAULT_PRIORITY = 10


def set_realtime(priority: int | None = DEFAULT_PRIORITY) -> bool:
    """Put the calling thread in ``SCHED_FIFO`` at ``priority`` (None: back to normal).

    Returns True on success, False if the platform or the permissions do not allow it.
    """
    if not hasattr(os, "sched_setscheduler"):
        return False
    try:
        if priority is None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        else:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        log.warning("real-time scheduling not available: %s", exc)
        return False
    return True


def is_realtime() -> bool:
    """True if the calling thread runs under ``SCHED_FIFO``."""
    return hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) == os.SCHED_FIFO
