"""The bridge against a real backend that sheds load (503 + Retry-After): the uploader waits as
told, retries, and delivers every journaled sample once; a shed claim is a warning, not an
error; a heartbeat is not shed by a full line and goes before the uploads in it (uvicorn
subprocess, SQLite)."""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from bridge.client import BackendClient, retry_after_s
from bridge.clock import MonotonicClock
from bridge.drivers import SimulatedDevice
from bridge.journal import Journal
from bridge.service import Bridge, BridgeConfig
from bridge.uploader import Uploader
from tests.api.test_load_shedding import (
    bridge_chunk,
    device_client,
    run_locked,
    start_run,
    wait_until_busy,
)
from tests.bridge.live_backend import LiveBackend

N_CHUNKS = 6


def test_retry_after_header_values() -> None:
    assert [retry_after_s(v) for v in ("1", " 2.5 ", None, "Wed, 21 Oct 2026 07:28:00 GMT",
                                       "-1", "inf")] == [1.0, 2.5, None, None, None, None]


@pytest.mark.slow  # a uvicorn server; the Retry-After values are tested in process above
def test_uploader_waits_out_a_busy_server_and_loses_no_sample(tmp_path: Path) -> None:
    backend = LiveBackend(tmp_path, extra_env={"NMES_MAX_REQUESTS": "1",
                                               "NMES_REQUEST_QUEUE_S": "0"})
    backend.start()
    journal = Journal(tmp_path / "journal.sqlite3")
    client = BackendClient(backend.url, backend.token)
    uploader = Uploader(journal, client, base_delay_s=0.05, max_delay_s=5.0)
    try:
        with device_client(backend) as device:
            rid = start_run(backend, device)
            journal.open_run(rid, {"run_id": rid})
            for seq in range(N_CHUNKS):
                journal.add_chunk(rid, seq, bridge_chunk(seq))
            journal.finish_run(rid, {"status": "completed", "n_chunks": N_CHUNKS,
                                     "n_samples": N_CHUNKS * 100})
            blocked: list[httpx.Response] = []
            with run_locked(backend.db_url, rid):
                # the server's one request slot is held by a read that waits for the lock
                holder = threading.Thread(target=lambda: blocked.append(
                    device.get(f"/runs/{rid}")))
                holder.start()
                wait_until_busy(backend)
                uploader.start()
                for _ in range(400):  # until the uploader was told to wait and waited
                    if any(d >= 1.0 for d in uploader.delays_s):
                        break
                    threading.Event().wait(0.05)
                assert journal.pending_count() == N_CHUNKS + 1  # nothing delivered yet
            holder.join(60)
            assert uploader.drain(60.0), "the uploader did not drain the journal"
        assert [r.status_code for r in blocked] == [200]
        # the first backoff is 0.05 s: a wait of >= 1 s is the server's Retry-After
        assert max(uploader.delays_s) >= 1.0
        state = journal.run_state(rid)
        assert state is not None
        assert state["chunks"] == {"sent": N_CHUNKS} and state["finish_state"] == "sent"
        t = backend.samples_t_s(rid)
        expected = np.concatenate([bridge_chunk(seq)["t_s"] for seq in range(N_CHUNKS)])
        np.testing.assert_array_equal(t, expected)
        assert backend.run(rid)["status"] == "completed"
    finally:
        uploader.stop()
        client.close()
        journal.close()
        backend.close()


@pytest.mark.slow  # a uvicorn server
def test_a_busy_backend_refusing_a_claim_is_a_warning_not_an_error(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    backend = LiveBackend(tmp_path, extra_env={"NMES_MAX_REQUESTS": "1",
                                               "NMES_REQUEST_QUEUE_S": "0"})
    backend.start()
    clock = MonotonicClock()
    bridge = Bridge(BridgeConfig(backend_url=backend.url, token=backend.token,
                                 journal_path=tmp_path / "journal.sqlite3"),
                    SimulatedDevice.from_preset("healthy", 3, clock).device(), clock=clock)
    try:
        with device_client(backend) as device:
            rid = start_run(backend, device)
            with run_locked(backend.db_url, rid):
                holder = threading.Thread(target=lambda: device.get(f"/runs/{rid}"))
                holder.start()  # holds the server's one slot
                wait_until_busy(backend)
                with caplog.at_level(logging.INFO, logger="bridge.service"):
                    assert bridge.claim_and_run(0.5) is None
            holder.join(60)
        claims = [r for r in caplog.records if "claim" in r.getMessage()]
        assert claims and all(r.levelno == logging.WARNING for r in claims)
        assert "503" in claims[0].getMessage()
        assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    finally:
        bridge.close()
        backend.close()


@pytest.mark.slow  # a uvicorn server; the line's order is tested in process (test_load_shedding)
def test_a_full_line_still_takes_a_heartbeat_first(tmp_path: Path) -> None:
    backend = LiveBackend(tmp_path, extra_env={"NMES_MAX_REQUESTS": "1",
                                               "NMES_REQUEST_QUEUE_S": "30",
                                               "NMES_REQUEST_LINE": "2"})
    backend.start()
    answered: list[tuple[str, int]] = []
    try:
        with device_client(backend) as device:
            rid = start_run(backend, device)

            def call(name: str, method: str, path: str, body: Any) -> None:
                r = device.request(method, path, json=body)
                answered.append((name, r.status_code))

            with run_locked(backend.db_url, rid):
                threads = [threading.Thread(target=call, args=(
                    "holder", "GET", f"/runs/{rid}", None))]
                threads[0].start()  # holds the one slot, waiting for the lock
                for seq in range(2):  # fill the line
                    threads.append(threading.Thread(target=call, args=(
                        f"put{seq}", "PUT", f"/runs/{rid}/chunks/{seq}", bridge_chunk(seq))))
                    threads[-1].start()
                wait_until_busy(backend)  # the line is full: /readyz is shed at once
                threads.append(threading.Thread(target=call, args=(
                    "heartbeat", "POST", "/heartbeat",
                    {"bridge_version": "test", "state": "running", "run_id": rid})))
                threads[-1].start()
                threading.Event().wait(0.5)  # the heartbeat reaches the server's line
                assert answered == []
            for th in threads:
                th.join(60)
        # not shed although the line was full, and served before the uploads ahead of it
        assert answered[:2] == [("holder", 200), ("heartbeat", 200)], answered
        assert sorted(name for name, _ in answered[2:]) == ["put0", "put1"], answered
        assert all(code in (200, 201) for _, code in answered[2:]), answered
    finally:
        backend.close()
