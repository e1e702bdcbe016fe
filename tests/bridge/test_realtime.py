"""The bridge's scheduling policy (bridge/realtime.py): which thread gets which priority.

The effect on lateness is measured by ``nmes bench bridge`` (a benchmark, not a test: tests
never assert times). These tests need ``SCHED_FIFO`` (root or CAP_SYS_NICE) and skip without.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Iterator

import pytest

from bridge import realtime
from bridge.realtime import (
    CONTROL_PRIORITY,
    HELPER_PRIORITY,
    as_helper,
    clear_process_realtime,
    set_process_realtime,
)


def policy_of(thread_id: int) -> tuple[int, int]:
    """(scheduling policy, priority) of a thread by native id."""
    return os.sched_getscheduler(thread_id), os.sched_getparam(thread_id).sched_priority


@pytest.fixture
def fifo_allowed() -> Iterator[None]:
    if not realtime.set_realtime(CONTROL_PRIORITY):
        pytest.skip("SCHED_FIFO is not permitted here (needs root or CAP_SYS_NICE)")
    realtime.set_realtime(None)
    yield
    clear_process_realtime()


class Waiting(threading.Thread):
    """A helper that waits until told to end, and can run a function in itself first."""

    def __init__(self, first: object = None) -> None:
        super().__init__(daemon=True)
        self.first = first
        self.ready = threading.Event()
        self.end = threading.Event()

    def run(self) -> None:
        if callable(self.first):
            self.first()
        self.ready.set()
        self.end.wait(30)


def test_control_thread_is_above_the_helpers_and_helpers_above_normal(fifo_allowed: None) -> None:
    helper = Waiting()
    helper.start()
    helper.ready.wait(5)
    assert set_process_realtime()
    assert helper.native_id is not None
    assert policy_of(0) == (os.SCHED_FIFO, CONTROL_PRIORITY)
    assert policy_of(helper.native_id) == (os.SCHED_FIFO, HELPER_PRIORITY)
    assert 0 < HELPER_PRIORITY < CONTROL_PRIORITY
    assert sys.getswitchinterval() == pytest.approx(realtime.SWITCH_INTERVAL_S)
    helper.end.set()
    helper.join(5)


def test_a_thread_the_control_thread_creates_drops_to_the_helper_priority(
        fifo_allowed: None) -> None:
    assert set_process_realtime()
    inherited, dropped = Waiting(), Waiting(first=as_helper)
    for t in (inherited, dropped):
        t.start()
        t.ready.wait(5)
    assert inherited.native_id is not None and dropped.native_id is not None
    assert policy_of(inherited.native_id) == (os.SCHED_FIFO, CONTROL_PRIORITY)
    assert policy_of(dropped.native_id) == (os.SCHED_FIFO, HELPER_PRIORITY)
    for t in (inherited, dropped):
        t.end.set()
        t.join(5)


def test_clearing_puts_every_thread_back_to_normal(fifo_allowed: None) -> None:
    helper = Waiting()
    helper.start()
    helper.ready.wait(5)
    assert set_process_realtime()
    clear_process_realtime()
    assert helper.native_id is not None
    assert policy_of(0) == (os.SCHED_OTHER, 0)
    assert policy_of(helper.native_id) == (os.SCHED_OTHER, 0)
    assert sys.getswitchinterval() != pytest.approx(realtime.SWITCH_INTERVAL_S)
    helper.end.set()
    helper.join(5)


def test_as_helper_leaves_a_normal_thread_normal() -> None:
    clear_process_realtime()
    as_helper()
    assert policy_of(0) == (os.SCHED_OTHER, 0)
