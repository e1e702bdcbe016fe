"""Device writes of one run under real concurrency: a uvicorn process, client threads released
together by a barrier, on SQLite and on PostgreSQL (each defect of issue 12 reproduced).

Each trial is a fresh run; the checks are on what the server stored, never on timings.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from backend.models import Run
from backend.services import recording_store as store
from tests.api.world import chunk_body
from tests.bridge.live_backend import LiveBackend
from tests.support import PG_ENV, pg_database

TRIALS = 12
STACKS = [pytest.param("sqlite", id="sqlite"),
          pytest.param("postgres", id="postgres", marks=pytest.mark.postgres)]


@pytest.fixture(scope="module", params=STACKS)
def backend(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory,
            worker_id: str) -> Iterator[LiveBackend]:
    """A running backend on a fresh database of the stack."""
    tmp = tmp_path_factory.mktemp("races")
    if request.param == "sqlite":
        live = LiveBackend(tmp)
        live.start()
        yield live
        live.close()
        return
    with pg_database(os.environ[PG_ENV], f"nmes_races_{worker_id}_{os.getpid()}") as url:
        live = LiveBackend(tmp, db_url=url)
        live.start()
        yield live
        live.close()


@pytest.fixture
def device(backend: LiveBackend) -> Iterator[httpx.Client]:
    """An HTTP client with the device's token (a pool large enough for the racing threads)."""
    with httpx.Client(base_url=backend.url + "/api/v1/device", timeout=30,
                      headers={"Authorization": f"Bearer {backend.token}"}) as client:
        yield client


def race(client: httpx.Client, *calls: tuple[str, str, Any]) -> list[httpx.Response]:
    """Send the ``(method, path, json)`` requests from threads released at the same instant;
    their answers in order."""
    barrier = threading.Barrier(len(calls))
    out: list[Any] = [None] * len(calls)

    def go(i: int) -> None:
        method, path, body = calls[i]
        barrier.wait()
        out[i] = client.request(method, path, json=body)

    threads = [threading.Thread(target=go, args=(i,)) for i in range(len(calls))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    assert all(isinstance(r, httpx.Response) for r in out), out
    return out


def start_run(backend: LiveBackend, device: httpx.Client) -> int:
    """Plan, confirm, claim and start a controlled run; its id."""
    rid = backend.plan_controlled(duration_s=10.0)
    assert device.get("/runs/next").json()["run_id"] == rid
    assert device.post(f"/runs/{rid}/started", json={}).status_code == 200
    return rid


def end_run(backend: LiveBackend, rid: int) -> None:
    """Clean-up between trials: mark a run stopped so that the session can plan the next."""
    with backend.app.state.sessionmaker() as db:
        run = db.get(Run, rid)
        assert run is not None
        if run.status not in ("completed", "stopped"):
            run.status = "stopped"
            db.commit()


def stored_t_s(backend: LiveBackend, rid: int) -> np.ndarray:
    """Every stored sample time of a run, in chunk order."""
    with backend.app.state.sessionmaker() as db:
        run = db.get(Run, rid)
        assert run is not None
        return store.load_columns(db, run_id=rid, columns=run.columns or ["t_s"])["t_s"]


def finish_body(n_chunks: int, n_samples: int) -> dict[str, Any]:
    """A completed run's finish report."""
    return {"status": "completed", "n_chunks": n_chunks, "n_samples": n_samples}


# a uvicorn server per stack; test_device_runs.py covers the device API in process
@pytest.mark.slow
def test_finish_racing_the_last_chunk_always_finalises(backend: LiveBackend,
                                                       device: httpx.Client) -> None:
    stuck = []
    for _ in range(TRIALS):
        rid = start_run(backend, device)
        for seq in range(2):
            assert device.put(f"/runs/{rid}/chunks/{seq}",
                              json=chunk_body(seq * 0.5, 100)).status_code == 201
        put, fin = race(device, ("PUT", f"/runs/{rid}/chunks/2", chunk_body(1.0, 100)),
                        ("POST", f"/runs/{rid}/finish", finish_body(3, 300)))
        assert put.status_code == 201 and fin.status_code == 200, (put.text, fin.text)
        row = backend.run(rid)
        if row["status"] != "completed":
            stuck.append((rid, row["status"], fin.json()))
        else:
            assert row["n_samples"] == 300 and row["metrics"]["n_samples"] == 300
        end_run(backend, rid)
    assert not stuck, f"runs left unfinished after finish raced the last chunk: {stuck}"


# a uvicorn server per stack; test_device_runs.py covers the device API in process
@pytest.mark.slow
def test_overlapping_neighbours_sent_together_store_one(backend: LiveBackend,
                                                        device: httpx.Client) -> None:
    both = []
    for _ in range(TRIALS):
        rid = start_run(backend, device)
        # chunk 1 starts inside chunk 0's time range: only one of them may be stored
        first, second = race(device, ("PUT", f"/runs/{rid}/chunks/0", chunk_body(0.0, 100)),
                             ("PUT", f"/runs/{rid}/chunks/1", chunk_body(0.25, 100)))
        codes = sorted([first.status_code, second.status_code])
        if codes != [201, 422]:
            both.append((rid, codes))
        t_s = stored_t_s(backend, rid)
        assert np.all(np.diff(t_s) > 0), f"run {rid}: the stored recording goes back in time"
        end_run(backend, rid)
    assert not both, f"overlapping chunks both answered (expected one 201, one 422): {both}"


# a uvicorn server per stack; test_device_runs.py covers the device API in process
@pytest.mark.slow
def test_finish_and_a_stray_chunk_together_leave_a_consistent_run(
        backend: LiveBackend, device: httpx.Client) -> None:
    """A chunk beyond the n_chunks reported at the same moment: either the chunk is refused
    (409) and the run completes, or the finish is refused (409) naming the stored chunk."""
    for _ in range(TRIALS // 2):
        rid = start_run(backend, device)
        assert device.put(f"/runs/{rid}/chunks/0", json=chunk_body(0.0, 100)).status_code == 201
        stray, fin = race(device, ("PUT", f"/runs/{rid}/chunks/1", chunk_body(0.5, 100)),
                          ("POST", f"/runs/{rid}/finish", finish_body(1, 100)))
        row = backend.run(rid)
        if fin.status_code == 200:
            assert stray.status_code == 409 and "beyond" in stray.json()["detail"]
            assert row["status"] == "completed" and row["n_chunks"] == 1
        else:
            assert (stray.status_code, fin.status_code) == (201, 409), (stray.text, fin.text)
            assert "chunk 1" in fin.json()["detail"] and row["status"] == "running"
        end_run(backend, rid)


# a uvicorn server per stack; test_device_runs.py covers the device API in process
@pytest.mark.slow
def test_concurrent_identical_retries_store_one_chunk(backend: LiveBackend,
                                                      device: httpx.Client) -> None:
    rid = start_run(backend, device)
    body = chunk_body(0.0, 200)
    answers = race(device, *[("PUT", f"/runs/{rid}/chunks/0", body)] * 4)
    assert sorted(r.status_code for r in answers) == [200, 200, 200, 201]
    row = backend.run(rid)
    assert (row["n_chunks"], row["n_samples"]) == (1, 200)
    end_run(backend, rid)
