"""The bridge against the real backend (uvicorn subprocess, SQLite): crashes and link loss.

Real clock throughout: these tests are about real time (a run, a crash, a restart), so they
are marked slow. Each asserts on what the backend stored, never on wall-clock durations.
"""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.clock import MonotonicClock
from bridge.drivers import SimulatedDevice
from bridge.realtime import clear_process_realtime, set_process_realtime
from bridge.runner import RunEnd
from bridge.safety import MAX_PW_HOLD_LIMIT_S, SafetyConfig
from bridge.service import Bridge, BridgeConfig
from tests.bridge.live_backend import LiveBackend
from tests.support.processes import nmes

pytestmark = pytest.mark.slow
TS = 0.005


class BridgeThread:
    """An in-process bridge on a simulated knee, claiming one run in a thread."""

    def __init__(self, backend: LiveBackend, tmp_path: Path, *, link_lost_s: float) -> None:
        clock = MonotonicClock()
        self.journal = tmp_path / "journal.sqlite3"
        self.sim = SimulatedDevice.from_preset("healthy", 3, clock)
        config = BridgeConfig(backend_url=backend.url, token=backend.token,
                              journal_path=self.journal,
                              # these tests are about the link and the journal, not the
                              # hold rule (its own tests keep 100 ms): its largest limit, as
                              # a host's 100 ms freeze of this VM (100 ms stolen, all CPUs,
                              # fresh-clone run of 2026-12-23) stopped a run here
                              safety=SafetyConfig(link_lost_s=link_lost_s,
                                                  max_pw_hold_s=MAX_PW_HOLD_LIMIT_S),
                              upload_base_delay_s=0.05, upload_max_delay_s=0.5)
        self.bridge = Bridge(config, self.sim.device(), clock=clock)
        self.bridge.start()
        self.outcome: RunEnd | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        # the scheduling `nmes bridge` uses (this thread is the control thread, the test's
        # own threads share its GIL as a bridge's helpers do); nothing changes without root
        set_process_realtime()
        try:
            # a loaded backend can take long to hand the run out: the claim is retried
            deadline = time.monotonic() + 60.0
            while self.outcome is None and time.monotonic() < deadline:
                self.outcome = self.bridge.claim_and_run(2.0)
        finally:
            clear_process_realtime()

    def join(self, timeout_s: float = 60.0) -> RunEnd:
        self.thread.join(timeout_s)
        assert self.outcome is not None, "the bridge did not run the planned run"
        return self.outcome

    def close(self) -> bool:
        return self.bridge.close()


def wait_for_samples(backend: LiveBackend, run_id: int, n: int,
                     bt: BridgeThread | None = None, timeout_s: float = 90) -> None:
    """Until the backend holds ``n`` samples of the run; with ``bt``, fails at once saying
    why when its bridge ended first (it never claimed the run, or stopped it earlier)."""
    deadline = time.monotonic() + timeout_s
    while (held := backend.samples_t_s(run_id).size) < n:
        if bt is not None and not bt.thread.is_alive():
            end = bt.outcome
            assert end is not None, "the bridge never claimed the planned run"
            assert end.n_samples >= n, (f"the bridge ended the run at {end.stop_t_s} s "
                                        f"({end.stop_cause}, {end.n_samples} samples)")
        assert time.monotonic() < deadline, f"fewer than {n} samples arrived ({held})"
        time.sleep(0.05)


def journaled_t_s(journal: Path, run_id: int) -> list[float]:
    """Every sample time the bridge journaled for the run (what it recorded), in order."""
    with sqlite3.connect(journal) as db:
        rows = db.execute("SELECT body FROM chunks WHERE run_id=? ORDER BY seq", (run_id,))
        return [t for (body,) in rows for t in json.loads(body)["t_s"]]


def assert_stored_once(backend: LiveBackend, run_id: int, journal: Path, n_samples: int) -> None:
    """The backend holds exactly the samples the bridge recorded, each once, in order.

    (On a loaded machine a tick that overruns skips a sample slot, so the recorded times are
    the 5 ms grid with rare gaps, never duplicates.)
    """
    recorded = journaled_t_s(journal, run_id)
    stored = backend.samples_t_s(run_id)
    assert len(recorded) == n_samples == stored.size
    np.testing.assert_array_equal(stored, recorded)
    assert np.all(np.diff(stored) > 0)
    np.testing.assert_allclose(stored / TS, np.round(stored / TS), atol=1e-6)  # on the grid
    assert backend.run(run_id)["n_samples"] == n_samples


def test_backend_crash_mid_run_every_sample_stored_once(backend: LiveBackend,
                                                        tmp_path: Path) -> None:
    run_id = backend.plan_controlled(8.0)
    bt = BridgeThread(backend, tmp_path, link_lost_s=30.0)
    try:
        wait_for_samples(backend, run_id, 400, bt)
        backend.kill()  # mid-run: uploads and the command poll fail for a while
        time.sleep(1.5)
        backend.start()
        outcome = bt.join()
        assert outcome.status == "completed" and outcome.n_samples > 800
        # every planned tick was recorded or counted late (a loaded machine skips some)
        assert outcome.n_samples + outcome.timing.missed_deadlines >= 1600
        assert backend.wait_status(run_id, ("completed", "stopped"), 30) == "completed"
        assert_stored_once(backend, run_id, bt.journal, outcome.n_samples)
    finally:
        assert bt.close()


def bridge_process(backend: LiveBackend, name: str, journal: Path) -> subprocess.Popen[bytes]:
    """``nmes bridge --simulated healthy`` as process ``name`` of the backend's supervisor."""
    return backend.processes.start(name, nmes(
        "bridge", "--backend", backend.url, "--token", backend.token, "--simulated", "healthy",
        "--seed", "3", "--journal", str(journal),
        "--max-pw-hold-ms", str(round(MAX_PW_HOLD_LIMIT_S * 1000))))  # as BridgeThread


def journaled_samples(journal: Path, run_id: int) -> int:
    with sqlite3.connect(journal) as db:
        return int(db.execute("SELECT COALESCE(SUM(n_samples), 0) FROM chunks WHERE run_id=?",
                              (run_id,)).fetchone()[0])


def test_bridge_crash_mid_run_journal_delivered_and_run_stopped(backend: LiveBackend,
                                                                tmp_path: Path) -> None:
    run_id = backend.plan_controlled(30.0)
    journal = tmp_path / "journal.sqlite3"
    bridge_process(backend, "bridge-1", journal)
    try:
        wait_for_samples(backend, run_id, 600)
    finally:
        backend.processes.kill("bridge-1")  # SIGKILL: no clean-up, no finish report
    n_journaled = journaled_samples(journal, run_id)
    assert n_journaled >= 600
    assert backend.run(run_id)["status"] == "running"
    bridge_process(backend, "bridge-2", journal)
    try:
        assert backend.wait_status(run_id, ("completed", "stopped"), 60) == "stopped"
        row = backend.run(run_id)
        # the backend's cause list has no bridge_restart yet: the bridge then sends bridge_error
        assert row["stop_cause"] in ("bridge_restart", "bridge_error")
        assert_stored_once(backend, run_id, journal, n_journaled)
    finally:  # Ctrl-C: clean exit
        assert backend.processes.stop("bridge-2", signal.SIGINT, timeout_s=30) == 0, \
            backend.processes.log("bridge-2")


def test_link_lost_stops_stimulation_and_keeps_the_data(backend: LiveBackend,
                                                        tmp_path: Path) -> None:
    run_id = backend.plan_controlled(30.0)
    # long enough that a slow answer of a loaded backend is not a lost link
    bt = BridgeThread(backend, tmp_path, link_lost_s=3.0)
    try:
        wait_for_samples(backend, run_id, 400, bt)
        backend.kill()
        outcome = bt.join()
        assert outcome.stop_cause == "link_lost" and outcome.stop_t_s is not None
        assert 2.0 <= outcome.stop_t_s < 30.0
        assert bt.sim.knee.pw_us == 0.0 and bt.sim.stop_count >= 1
        backend.start()
        assert backend.wait_status(run_id, ("completed", "stopped"), 30) == "stopped"
        assert backend.run(run_id)["stop_cause"] == "link_lost"
        assert_stored_once(backend, run_id, bt.journal, outcome.n_samples)
    finally:
        assert bt.close()


def test_browser_stop_reaches_the_bridge(backend: LiveBackend, tmp_path: Path) -> None:
    run_id = backend.plan_controlled(30.0)
    bt = BridgeThread(backend, tmp_path, link_lost_s=3.0)
    try:
        wait_for_samples(backend, run_id, 400, bt)
        signal = bt.bridge.current_signal
        assert signal is not None
        pressed = time.monotonic()
        backend.request_stop(run_id)
        outcome = bt.join()
        assert outcome.stop_cause == "browser_stop"
        assert signal.received_at is not None
        print(f"browser stop: request -> bridge {1e3 * (signal.received_at - pressed):.1f} ms, "
              f"bridge -> PW 0 {1e3 * (outcome.stop_latency_s or 0):.1f} ms")
        assert bt.sim.knee.pw_us == 0.0
        assert backend.wait_status(run_id, ("completed", "stopped"), 30) == "stopped"
        assert backend.run(run_id)["stop_cause"] == "browser_stop"
        assert_stored_once(backend, run_id, bt.journal, outcome.n_samples)
    finally:
        assert bt.close()
