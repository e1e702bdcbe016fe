"""Store-and-forward: the journal survives a killed process, the uploader retries with backoff
and delivers exactly once, and it never holds up the control loop."""

from __future__ import annotations

import os
import sqlite3
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bridge.client import ApiResponse, LinkError
from bridge.journal import ChunkBuffer, Journal, JournalWriter
from bridge.uploader import Uploader, backoff_delay_s
from tests.bridge.rig import Rig, controlled_plan
from tests.support import REPO_ROOT
from tests.support.processes import Processes


class ContractBackend:
    """An in-memory implementation of the device API's delivery contract (idempotent chunks).

    ``script`` lists what the next calls do: "link" (network error before the backend sees
    the call), "lost" (stored, but the answer is lost), an int (answer with that status,
    nothing stored), or "ok".
    """

    def __init__(self, script: list[Any] | None = None) -> None:
        self.script = list(script or [])
        self.chunks: dict[tuple[int, int], dict[str, Any]] = {}
        self.finished: dict[int, dict[str, Any]] = {}
        self.calls = 0
        self.stored_twice = 0
        self.known_causes: set[str] | None = None
        self.block = threading.Event()
        self.block.set()

    def _step(self) -> Any:
        self.calls += 1
        self.block.wait()
        return self.script.pop(0) if self.script else "ok"

    def put_chunk(self, run_id: int, seq: int, body: dict[str, Any]) -> ApiResponse:
        action = self._step()
        if action == "link":
            raise LinkError("connection refused")
        if isinstance(action, int):
            return ApiResponse(action, {"detail": "scripted"})
        key = (run_id, seq)
        if key in self.chunks:
            if self.chunks[key] != body:
                return ApiResponse(409, {"detail": "different content"})
            status = 200
        else:
            self.chunks[key] = body
            status = 201
        if action == "lost":
            raise LinkError("answer lost")
        return ApiResponse(status, {"stored": status == 201})

    def finish(self, run_id: int, report: dict[str, Any]) -> ApiResponse:
        action = self._step()
        if action == "link":
            raise LinkError("connection refused")
        if isinstance(action, int):
            return ApiResponse(action, {"detail": "scripted"})
        if self.known_causes is not None and report.get("stop_cause") not in (
                self.known_causes | {None}):
            return ApiResponse(422, {"detail": "stop_cause: unknown"})
        self.finished[run_id] = report
        return ApiResponse(200, {"status": report["status"]})


def journal_with_chunks(path: Path, n_chunks: int, *, finish: bool = True) -> Journal:
    """A journal with one run of ``n_chunks`` chunks of 3 samples (and its finish report)."""
    journal = Journal(path)
    journal.open_run(1, {"run_id": 1})
    writer = JournalWriter(journal)
    buf = ChunkBuffer(1, writer, chunk_samples=3)
    for k in range(3 * n_chunks):
        buf.add(k * 0.005, 10.0, 9.0 + k, 100.0, {"u_us": float(k)})
    if finish:
        writer.submit("finish_run", 1, {"status": "completed", "stop_cause": None,
                                        "n_chunks": n_chunks, "n_samples": 3 * n_chunks})
    writer.close()
    return journal


def deliver(journal: Journal, api: ContractBackend, **kwargs: float) -> Uploader:
    """Run an uploader until the journal is drained."""
    uploader = Uploader(journal, api, **kwargs)
    uploader.start()
    try:
        assert uploader.drain(10.0), "uploader did not drain the journal"
    finally:
        uploader.stop()
    return uploader


@pytest.mark.parametrize("rate_hz, per_chunk", [(200, 100), (50, 25)])
def test_a_chunk_spans_at_most_half_a_second_of_run_time(tmp_path: Path, rate_hz: int,
                                                         per_chunk: int) -> None:
    """What a killed bridge loses is the buffer: at 50 Hz it holds 25 samples, not 100."""
    journal = Journal(tmp_path / "j.db")
    journal.open_run(1, {"run_id": 1})
    writer = JournalWriter(journal)
    buf = ChunkBuffer(1, writer)  # the defaults: 100 samples, 0.5 s
    n = 3 * rate_hz  # 3 s
    for k in range(n):
        buf.add(k / rate_hz, 10.0, 9.0, 100.0, {})
    buf.flush()
    writer.close()
    sizes = [len(c["t_s"]) for c in journal.chunks_of(1)]
    assert sizes == [per_chunk] * (n // per_chunk)
    with pytest.raises(ValueError, match="chunk_max_s"):
        ChunkBuffer(1, writer, chunk_max_s=0.0)
    journal.close()


def test_backoff_doubles_and_is_capped() -> None:
    delays = [backoff_delay_s(k, 0.2, 5.0) for k in range(8)]
    assert delays == [0.2, 0.4, 0.8, 1.6, 3.2, 5.0, 5.0, 5.0]
    assert backoff_delay_s(10_000, 0.2, 5.0) == 5.0


def test_uploader_retries_with_backoff_until_delivered(tmp_path: Path) -> None:
    journal = journal_with_chunks(tmp_path / "j.db", 4)
    api = ContractBackend(["link", "link", 503, "link", 429, "link", "link"])
    uploader = deliver(journal, api, base_delay_s=0.01, max_delay_s=0.04)
    assert uploader.delays_s == [0.01, 0.02, 0.04, 0.04, 0.04, 0.04, 0.04]
    assert sorted(api.chunks) == [(1, 0), (1, 1), (1, 2), (1, 3)]
    assert api.finished[1]["n_chunks"] == 4
    assert journal.run_state(1)["chunks"] == {"sent": 4}  # type: ignore[index]


def test_lost_answers_are_resent_and_stored_once(tmp_path: Path) -> None:
    journal = journal_with_chunks(tmp_path / "j.db", 3)
    api = ContractBackend(["lost", "ok", "lost", "lost"])
    deliver(journal, api, base_delay_s=0.001)
    assert len(api.chunks) == 3 and api.calls >= 3 + 3 + 1
    assert [api.chunks[(1, s)]["t_s"][0] for s in range(3)] == [0.0, 0.015, 0.03]


def test_a_rejected_chunk_is_kept_with_its_reason_and_not_retried(tmp_path: Path) -> None:
    journal = journal_with_chunks(tmp_path / "j.db", 3)
    api = ContractBackend([409])
    deliver(journal, api, base_delay_s=0.001)
    state = journal.run_state(1)
    assert state is not None and state["chunks"] == {"rejected": 1, "sent": 2}
    assert api.calls == 3 + 1  # the rejected chunk was sent once only
    assert len(journal.chunks_of(1)) == 3  # still in the journal


def test_a_cause_unknown_to_the_backend_falls_back_to_bridge_error(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "j.db")
    journal.open_run(5, {})
    journal.finish_run(5, {"status": "stopped", "stop_cause": "bridge_restart", "n_chunks": 0,
                           "n_samples": 0})
    api = ContractBackend()
    api.known_causes = {"bridge_error", "browser_stop"}
    deliver(journal, api)
    assert api.finished[5]["stop_cause"] == "bridge_error"


CHILD = """
import sys
from pathlib import Path
from bridge.clock import MonotonicClock
from bridge.drivers import SimulatedDevice
from bridge.journal import ChunkBuffer, Journal, JournalWriter
from bridge.plan import RunPlan
from bridge.runner import Runner
from bridge.safety import MAX_PW_HOLD_LIMIT_S, SafetyConfig
from tests.bridge.rig import controlled_plan
clock = MonotonicClock()
journal = Journal(Path(sys.argv[1]))
plan_json = controlled_plan(duration_s=30.0)
journal.open_run(1, plan_json)
writer = JournalWriter(journal)
device = SimulatedDevice.from_preset("healthy", 3, clock).device()
# The journal is the subject, not the timing rules: on a crowded CI machine a 100 ms gap
# between two control updates would end the run before 8 chunks, so they sit at their widest.
config = SafetyConfig(link_lost_s=None, max_pw_hold_s=MAX_PW_HOLD_LIMIT_S,
                      max_angle_age_s=MAX_PW_HOLD_LIMIT_S)
Runner(device, clock, config=config).execute(
    RunPlan.from_json(plan_json), ChunkBuffer(1, writer, 20))
"""


def committed_chunks(path: Path) -> int:
    try:
        with sqlite3.connect(path, timeout=1.0) as db:
            return int(db.execute("SELECT COUNT(*) FROM chunks").fetchone()[0])
    except sqlite3.OperationalError:
        return 0


@pytest.mark.slow
def test_journaled_samples_survive_a_killed_bridge_and_are_delivered(
        tmp_path: Path, processes: Processes) -> None:
    path = tmp_path / "journal.db"
    child = processes.start("bridge-child", [sys.executable, "-c", CHILD, str(path)],
                            {**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    try:
        deadline = time.monotonic() + 60.0
        while committed_chunks(path) < 8:  # 8 chunks of 20 samples: 0.8 s of the run
            assert child.poll() is None, \
                f"the bridge child died on its own\n{processes.log('bridge-child')}"
            assert time.monotonic() < deadline, "the child journaled nothing"
            time.sleep(0.05)
    finally:
        processes.kill("bridge-child")
    journal = Journal(path)
    assert journal.recover_interrupted() == [1]
    assert journal.recover_interrupted() == []  # already closed
    chunks = journal.chunks_of(1)
    t = [x for c in chunks for x in c["t_s"]]
    assert len(chunks) >= 8 and all(len(c["t_s"]) == 20 for c in chunks)
    ticks = np.round(np.asarray(t) / 0.005)
    np.testing.assert_allclose(ticks * 0.005, t, atol=1e-9)  # samples on the 5 ms grid
    # in order, none twice (a late tick on a loaded machine may skip one: the runner's design)
    assert ticks[0] == 0 and np.all(np.diff(ticks) >= 1)
    report = journal.run_state(1)["finish"]  # type: ignore[index]
    assert report["status"] == "stopped" and report["stop_cause"] == "bridge_restart"
    assert report["n_chunks"] == len(chunks) and report["n_samples"] == len(t)
    assert report["stop_t_s"] == pytest.approx(t[-1])
    api = ContractBackend()
    deliver(journal, api)
    assert sorted(api.chunks) == [(1, s) for s in range(len(chunks))]
    assert api.finished[1] == report


def test_a_stuck_uploader_never_holds_up_the_control_loop(rig: Rig) -> None:
    api = ContractBackend()
    api.block.clear()  # every upload call hangs until released
    uploader = Uploader(rig.journal, api)
    uploader.start()
    try:
        outcome, _ = rig.run(controlled_plan(duration_s=5.0))
        assert outcome.status == "completed" and outcome.timing.missed_deadlines == 0
        assert len(rig.samples()["t_s"]) == 1000  # all journaled while the upload hangs
        assert len(api.chunks) == 0
    finally:
        api.block.set()
        uploader.stop()
