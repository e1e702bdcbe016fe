"""Runs always end: device lease, unanswered stops, abandon, admin; late journal delivery."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.models import AuditEntry, Run
from backend.services import run_leases
from backend.sweeper import sweep_once
from tests.api.world import World, chunk_body, claim_and_start
from tests.bridge.live_backend import LiveBackend

SILENT_S = 0.2
"""How long the tests' device stays silent, beyond their lease of half of it."""


def sweep(world: World, *, lease_s: float = 60.0, stop_grace_s: float = 60.0) -> list[int]:
    """One pass of the run sweeper (what each API process does every second)."""
    published: list[tuple[int, dict[str, Any]]] = []
    ended = sweep_once(world.app.state.sessionmaker, lease_s=lease_s, stop_grace_s=stop_grace_s,
                       publish=lambda rid, event: published.append((rid, event)))
    assert [rid for rid, _ in published] == ended
    assert all(e["type"] == "status" and e["status"] == "stopped" for _, e in published)
    return ended


def run_row(db: Session, rid: int) -> Run:
    """A fresh read of a run."""
    db.expire_all()
    run = db.get(Run, rid)
    assert run is not None
    return run


def test_a_silent_device_loses_its_run_and_its_journal_still_arrives(world: World,
                                                                     db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    for seq in (0, 1):
        assert dev.put(f"/api/v1/device/runs/{rid}/chunks/{seq}",
                       json=chunk_body(seq * 0.5, 100)).status_code == 201
    assert sweep(world) == []  # well within the lease
    time.sleep(SILENT_S)
    assert sweep(world, lease_s=SILENT_S / 2) == [rid]
    run = run_row(db, rid)
    assert (run.status, run.stop_cause, run.server_stop_cause) == \
        ("stopped", "device_lost", "device_lost")
    assert run.n_samples == 200 and run.metrics is not None and run.metrics["n_samples"] == 200
    entry = db.scalars(select(AuditEntry).where(AuditEntry.actor_kind == "system")).one()
    assert entry.resource_id == str(rid) and entry.detail["cause"] == "device_lost"
    cmd = dev.get(f"/api/v1/device/runs/{rid}/commands").json()
    assert cmd["stop"] is True and cmd["cause"] == "device_lost"
    # the bridge comes back with its journal: late chunks and its finish report are kept
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/3",
                   json=chunk_body(1.5, 100)).status_code == 201
    assert run_row(db, rid).metrics["n_samples"] == 300  # type: ignore[index]
    late = db.scalars(select(AuditEntry).where(  # a late chunk is audited on its own
        AuditEntry.resource == "samples", AuditEntry.resource_id == str(rid))).all()
    assert [e.detail["seq"] for e in late] == [0, 3]
    fin = {"status": "stopped", "stop_cause": "link_lost", "stop_t_s": 2.0, "n_chunks": 4,
           "n_samples": 400}
    r = dev.post(f"/api/v1/device/runs/{rid}/finish", json=fin)
    assert r.status_code == 200 and r.json() == {"run_id": rid, "status": "stopped",
                                                 "missing_chunks": [2]}
    assert run_row(db, rid).metrics["missing_chunks"] == [2]  # type: ignore[index]
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/2",
                   json=chunk_body(1.0, 100)).status_code == 201
    run = run_row(db, rid)
    assert run.status == "stopped" and run.n_samples == 400
    assert run.finish_report is not None and run.finish_report["stop_cause"] == "link_lost"
    assert run.metrics is not None and run.metrics["n_samples"] == 400
    assert "missing_chunks" not in run.metrics
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/4", json=chunk_body(2.0, 10))
    assert r.status_code == 409 and "beyond" in r.json()["detail"]


@pytest.mark.slow
def test_heartbeats_and_polls_naming_the_run_renew_its_lease(world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    silent_s = run_leases.LEASE_RENEW_S + 0.2  # read-only requests renew at most this often
    for renew in (lambda: dev.post("/api/v1/device/heartbeat",
                                   json={"state": "running", "run_id": rid}),
                  lambda: dev.get(f"/api/v1/device/runs/{rid}/commands")):
        time.sleep(silent_s)
        assert renew().status_code == 200
        assert sweep(world, lease_s=silent_s / 2) == [], "the lease was renewed just now"
    # a heartbeat naming no run does not renew it
    time.sleep(silent_s)
    dev.post("/api/v1/device/heartbeat", json={"state": "idle"})
    assert sweep(world, lease_s=silent_s / 2) == [rid]


def test_an_unanswered_stop_ends_the_run(world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev, clin = world.client("device"), world.client("clinician")
    dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.0, 50))
    r = clin.post(f"/api/v1/runs/{rid}/stop")
    assert r.status_code == 200 and r.json()["status"] == "running"
    assert sweep(world, stop_grace_s=60) == []
    time.sleep(SILENT_S)
    assert sweep(world, stop_grace_s=SILENT_S / 2) == [rid]
    run = run_row(db, rid)
    assert (run.status, run.server_stop_cause, run.n_samples) == ("stopped", "browser_stop", 50)


def test_stopping_an_ending_run_ends_it_now(world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.0, 50))
    fin = {"status": "completed", "n_chunks": 2, "n_samples": 100}
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json=fin).json()["status"] == "ending"
    r = world.client("clinician").post(f"/api/v1/runs/{rid}/stop")
    assert r.status_code == 200 and r.json()["status"] == "stopped"
    run = run_row(db, rid)
    assert run.metrics is not None and run.metrics["missing_chunks"] == [1]
    assert world.client("clinician").post(f"/api/v1/runs/{rid}/stop").status_code == 409


def test_close_with_abandon_ends_a_running_run(world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev, clin = world.client("device"), world.client("clinician")
    dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.0, 50))
    sid = world.ids["session"]
    assert clin.post(f"/api/v1/sessions/{sid}/close", json={}).status_code == 409
    r = clin.post(f"/api/v1/sessions/{sid}/close", json={"abandon": True})
    assert r.status_code == 200 and r.json()["state"] == "closed"
    run = run_row(db, rid)
    assert (run.status, run.stop_cause, run.n_samples) == ("stopped", "session_abandoned", 50)
    assert dev.get(f"/api/v1/device/runs/{rid}/commands").json()["stop"] is True


def test_close_with_abandon_cancels_a_confirmed_run(world: World, db: Session) -> None:
    r = world.client("clinician").post(f"/api/v1/sessions/{world.ids['session']}/close",
                                       json={"abandon": True})
    assert r.status_code == 200
    assert run_row(db, world.ids["run"]).status == "cancelled"


def test_an_admin_can_end_a_run_a_clinician_of_another_clinic_cannot(world: World,
                                                                     db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    r = world.client("other_clinician").post(f"/api/v1/runs/{rid}/stop")
    assert r.status_code == 403
    assert world.client("admin").post(f"/api/v1/runs/{rid}/stop").status_code == 200
    time.sleep(SILENT_S)
    assert sweep(world, stop_grace_s=SILENT_S / 2) == [rid]
    assert run_row(db, rid).status == "stopped"


@pytest.fixture
def swept_backend(tmp_path: Path) -> Iterator[LiveBackend]:
    """A uvicorn backend whose own sweeper runs with a short lease and stop grace."""
    with pytest.MonkeyPatch.context() as env:
        env.setenv("NMES_DEVICE_LEASE_S", "1.5")
        env.setenv("NMES_STOP_GRACE_S", "1.0")
        env.setenv("NMES_RUN_SWEEP_S", "0.2")
        live = LiveBackend(tmp_path)
        live.start()
    yield live
    live.close()


def _start(live: LiveBackend, client: httpx.Client) -> int:
    rid = live.plan_controlled(duration_s=10.0)
    assert client.get("/runs/next").json()["run_id"] == rid
    assert client.post(f"/runs/{rid}/started", json={}).status_code == 200
    assert client.put(f"/runs/{rid}/chunks/0", json=chunk_body(0.0, 100)).status_code == 201
    return rid


@pytest.mark.slow  # a uvicorn server; sweep_once is tested in process above
def test_the_servers_sweeper_ends_lost_and_unanswered_runs(swept_backend: LiveBackend) -> None:
    live = swept_backend
    with httpx.Client(base_url=live.url + "/api/v1/device", timeout=30,
                      headers={"Authorization": f"Bearer {live.token}"}) as dev:
        rid = _start(live, dev)
        # the device goes silent: no heartbeat, chunk or poll
        assert live.wait_status(rid, ("stopped",), timeout_s=30) == "stopped"
        row: dict[str, Any] = live.run(rid)
        assert (row["server_stop_cause"], row["n_samples"]) == ("device_lost", 100)
        rid = _start(live, dev)
        live.request_stop(rid)  # the clinician's stop, never answered by the bridge
        assert live.wait_status(rid, ("stopped",), timeout_s=30) == "stopped"
        assert live.run(rid)["server_stop_cause"] == "browser_stop"
