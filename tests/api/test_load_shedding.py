"""A saturated server sheds load with 503 + Retry-After, never 500, and changes nothing; long
polls hold neither a request slot nor a database connection while they wait.

Real uvicorn processes on SQLite and on PostgreSQL, client threads. Saturation is made
deterministic, not timed: the test holds the run's lock (every chunk upload takes it first),
so the admitted uploads wait inside the server.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from sqlalchemy import select, text

from backend.admission import Admission, is_liveness
from backend.db import is_sqlite, make_engine
from backend.models import Device
from backend.services import accounts
from backend.settings import POOL_RESERVE, Settings
from tests.api.world import chunk_body
from tests.bridge.live_backend import LiveBackend
from tests.support import PG_ENV, pg_database

STACKS = [pytest.param("sqlite", id="sqlite"),
          pytest.param("postgres", id="postgres", marks=pytest.mark.postgres)]


@contextlib.contextmanager
def live_backend(stack: str, tmp: Path, name: str, env: dict[str, str]) -> Iterator[LiveBackend]:
    """A running backend of the stack with the extra environment ``env``."""
    if stack == "sqlite":
        live = LiveBackend(tmp, extra_env=env)
        live.start()
        try:
            yield live
        finally:
            live.close()
        return
    with pg_database(os.environ[PG_ENV], f"{name}_{os.getpid()}") as url:
        live = LiveBackend(tmp, db_url=url, extra_env=env)
        live.start()
        try:
            yield live
        finally:
            live.close()


@contextlib.contextmanager
def run_locked(url: str, run_id: int) -> Iterator[None]:
    """Hold the lock every write of the run takes first (its row on PostgreSQL, the database's
    write lock on SQLite) until the block ends."""
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            if is_sqlite(url):
                conn.exec_driver_sql("BEGIN IMMEDIATE")
            else:
                conn.execute(text("SELECT id FROM runs WHERE id = :id FOR UPDATE"),
                             {"id": run_id})
            try:
                yield
            finally:
                conn.rollback()
    finally:
        engine.dispose()


def bridge_chunk(seq: int) -> dict[str, object]:
    """Chunk ``seq`` of a run as the bridge sends it (0.5 s at 200 Hz, with ``u_us``)."""
    return chunk_body(seq * 0.5, 100, u_us=[0.0] * 100)


def start_run(backend: LiveBackend, device: httpx.Client) -> int:
    """Plan, confirm, claim and start a controlled run; its id."""
    rid = backend.plan_controlled(duration_s=30.0)
    assert device.get("/runs/next").json()["run_id"] == rid
    assert device.post(f"/runs/{rid}/started", json={}).status_code == 200
    return rid


def wait_until_busy(backend: LiveBackend) -> None:
    """Until the server sheds a request (``/readyz`` reads nothing locked: when admitted it
    answers at once)."""
    for _ in range(400):
        r = httpx.get(backend.url + "/readyz", timeout=30)
        if r.status_code == 503 and "retry-after" in r.headers:
            return
        threading.Event().wait(0.05)
    raise AssertionError("the server never became busy")


def device_client(backend: LiveBackend, token: str | None = None) -> httpx.Client:
    """An HTTP client of the device API with a device's token."""
    return httpx.Client(base_url=backend.url + "/api/v1/device", timeout=60,
                        headers={"Authorization": f"Bearer {token or backend.token}"})


def test_admission_hands_slots_over_in_order_and_sheds_beyond_its_line() -> None:
    async def scenario() -> list[object]:
        gate = Admission(max_requests=2, queue_s=5.0)
        assert await gate.acquire() and await gate.acquire()
        first = asyncio.create_task(gate.acquire())
        second = asyncio.create_task(gate.acquire())
        await asyncio.sleep(0)
        shed = await gate.acquire()  # the line is as long as the slots: shed at once
        gate.release()  # goes to the first in line
        got_first = await first
        assert not second.done()
        gate.release()
        got_second = await second
        impatient = Admission(max_requests=1, queue_s=0.01)
        assert await impatient.acquire()
        timed_out = await impatient.acquire()
        impatient.release()
        return [shed, got_first, got_second, gate.in_flight, timed_out, impatient.in_flight,
                await impatient.acquire()]

    assert asyncio.run(scenario()) == [False, True, True, 2, False, 0, True]


def test_a_longer_line_waits_instead_of_shedding() -> None:
    async def scenario() -> list[bool]:
        gate = Admission(max_requests=1, queue_s=5.0, max_line=3)
        assert await gate.acquire()
        line = [asyncio.create_task(gate.acquire()) for _ in range(3)]
        await asyncio.sleep(0)
        shed = await gate.acquire()  # the fourth waiter finds the line full
        for _ in line:
            gate.release()
        return [shed, *[await task for task in line]]

    assert asyncio.run(scenario()) == [False, True, True, True]


def test_liveness_requests_go_to_the_head_of_the_line() -> None:
    async def scenario() -> list[object]:
        gate = Admission(max_requests=1, queue_s=5.0, max_line=2)
        assert await gate.acquire()
        uploads = [asyncio.create_task(gate.acquire()) for _ in range(2)]
        await asyncio.sleep(0)
        shed = await gate.acquire()  # the line is full for an upload...
        beat = asyncio.create_task(gate.acquire(first=True))  # ...not for a heartbeat
        await asyncio.sleep(0)
        gate.release()  # the next slot goes to the heartbeat, behind it the uploads wait
        got_beat = await asyncio.wait_for(beat, 1.0)
        await asyncio.sleep(0.01)
        waiting = [not u.done() for u in uploads]
        for _ in range(3):
            gate.release()
        return [shed, got_beat, waiting, *[await u for u in uploads], gate.in_flight]

    assert asyncio.run(scenario()) == [False, True, [True, True], True, True, 0]
    assert is_liveness("/api/v1/device/heartbeat")
    assert is_liveness("/api/v1/device/runs/12/commands")
    assert not is_liveness("/api/v1/device/runs/12/chunks/3")
    assert not is_liveness("/api/v1/runs/12/commands")  # the browser's API: not a chair's


def test_a_pool_too_small_for_the_request_slots_is_refused() -> None:
    with pytest.raises(ValueError, match="NMES_DB_POOL_SIZE=5 is too small"):
        Settings(NMES_MAX_REQUESTS=4, NMES_DB_POOL_SIZE=5)
    assert Settings(NMES_MAX_REQUESTS=4).db_pool_size == 4 + POOL_RESERVE


# a uvicorn server per stack; the admission's order and shedding are tested in process above
@pytest.mark.slow
@pytest.mark.parametrize("stack", STACKS)
def test_saturated_server_answers_503_with_retry_after_and_stores_every_chunk_once(
        stack: str, tmp_path: Path) -> None:
    env = {"NMES_MAX_REQUESTS": "2", "NMES_REQUEST_QUEUE_S": "0"}
    n = 8
    with live_backend(stack, tmp_path, "nmes_shed", env) as backend, \
            device_client(backend) as device:
        rid = start_run(backend, device)
        answers: list[httpx.Response | None] = [None] * n
        barrier = threading.Barrier(n)

        def put(seq: int) -> None:
            barrier.wait()
            answers[seq] = device.put(f"/runs/{rid}/chunks/{seq}",
                                      json=bridge_chunk(seq))

        threads = [threading.Thread(target=put, args=(seq,)) for seq in range(n)]
        with run_locked(backend.db_url, rid):
            for th in threads:
                th.start()
            # two uploads hold the two slots (waiting for the lock): the other six are shed
            # at once, while the lock is still held
            for _ in range(600):
                if sum(r is not None for r in answers) >= n - 2:
                    break
                threading.Event().wait(0.05)
            shed = [r for r in answers if r is not None]
            assert len(shed) == n - 2
        for th in threads:
            th.join(timeout=60)
        codes = sorted(r.status_code for r in answers if r is not None)
        assert codes == [201, 201] + [503] * (n - 2)
        for r in shed:
            assert r.status_code == 503 and r.headers["retry-after"] == "1"
            assert "busy" in r.json()["detail"]
        for seq, r in enumerate(answers):  # the retries of the shed uploads are stored
            if r is not None and r.status_code == 503:
                again = device.put(f"/runs/{rid}/chunks/{seq}", json=bridge_chunk(seq))
                assert again.status_code == 201, again.text
        fin = device.post(f"/runs/{rid}/finish",
                          json={"status": "completed", "n_chunks": n, "n_samples": n * 100})
        assert fin.status_code == 200 and fin.json()["status"] == "completed", fin.text
        t = backend.samples_t_s(rid)
        assert t.size == n * 100 and np.all(np.diff(t) > 0)


@pytest.mark.slow  # a uvicorn server per stack
@pytest.mark.parametrize("stack", STACKS)
def test_waiting_long_polls_hold_no_request_slot_and_no_connection(stack: str,
                                                                   tmp_path: Path) -> None:
    # one request slot and a pool of 7 connections without overflow, 12 polls waiting
    env = {"NMES_MAX_REQUESTS": "1", "NMES_REQUEST_QUEUE_S": "0",
           "NMES_DB_POOL_SIZE": str(1 + POOL_RESERVE), "NMES_DB_MAX_OVERFLOW": "0",
           "NMES_DB_POOL_TIMEOUT_S": "1", "NMES_METRICS_TOKEN": "metrics-token"}
    with live_backend(stack, tmp_path, "nmes_polls", env) as backend, \
            device_client(backend) as device:
        rid = start_run(backend, device)
        with backend.app.state.sessionmaker() as db:
            clinic_id = db.scalars(select(Device.clinic_id)).one()
            tokens = [accounts.create_device(db, name=f"chair {i}", clinic_id=clinic_id)[1]
                      for i in range(2, 5)]
            db.commit()
        clients = [device_client(backend, token) for token in tokens]
        answered: list[httpx.Response] = []

        def poll(client: httpx.Client) -> None:
            for _ in range(200):  # shed while the others start (one slot): retried
                r = client.get("/runs/next", params={"wait_s": 25})
                if r.status_code != 503:
                    break
                threading.Event().wait(0.05)
            answered.append(r)

        polls = [threading.Thread(target=poll, args=(c,)) for c in clients for _ in range(4)]
        try:
            for th in polls:
                th.start()
            opened = 0
            for _ in range(200):  # until the server counts the 12 polls open
                page = httpx.get(backend.url + "/metrics",
                                 headers={"Authorization": "Bearer metrics-token"}).text
                opened = sum(int(float(line.split()[-1])) for line in page.splitlines()
                             if line.startswith('nmes_long_polls_open{kind="next"}'))
                if opened >= 12:
                    break
                threading.Event().wait(0.05)
            assert opened == 12, page[-2000:]
            stored = []
            for seq in range(3):  # a poll still starting may hold the slot a moment: retry
                for _ in range(50):
                    r = device.put(f"/runs/{rid}/chunks/{seq}", json=bridge_chunk(seq))
                    if r.status_code != 503:
                        break
                    threading.Event().wait(0.1)
                stored.append(r.status_code)
            assert stored == [201, 201, 201]
            assert answered == []  # every poll was still waiting meanwhile
        finally:
            for th in polls:
                th.join(timeout=40)
            for c in clients:
                c.close()
        assert sorted(r.status_code for r in answered) == [204] * 12
