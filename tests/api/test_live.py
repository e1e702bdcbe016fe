"""Live stream of a run's samples (SSE): in-process fan-out and through Redis."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from backend.app import create_app
from backend.settings import Settings
from tests.api.world import World, chunk_body, user_client

REDIS_URL = os.environ.get("NMES_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")


def collect(client: TestClient, run_id: int, out: list[dict[str, Any]]) -> None:
    with client.stream("GET", f"/api/v1/runs/{run_id}/live") as r:
        if r.status_code != 200:
            out.append({"event": "error", "status": r.status_code, "text": r.read().decode()})
            return
        event = ""
        for line in r.iter_lines():
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: "):
                out.append({"event": event, **json.loads(line[6:])})


def drive_run(world: World, run_id: int, *, wait_for: list[dict[str, Any]]) -> None:
    dev = world.client("device")
    r = dev.get("/api/v1/device/runs/next")
    assert r.status_code == 200, (r.status_code, r.text)
    assert r.json()["run_id"] == run_id
    deadline = time.monotonic() + 5
    while not wait_for and time.monotonic() < deadline:  # the subscriber is connected
        time.sleep(0.02)
    time.sleep(0.2)
    dev.post(f"/api/v1/device/runs/{run_id}/started", json={})
    dev.put(f"/api/v1/device/runs/{run_id}/chunks/0", json=chunk_body(0.0, 20))
    dev.put(f"/api/v1/device/runs/{run_id}/chunks/1", json=chunk_body(0.1, 20))
    dev.post(f"/api/v1/device/runs/{run_id}/finish",
             json={"status": "completed", "n_chunks": 2, "n_samples": 40})


def check_events(events: list[dict[str, Any]]) -> None:
    chunks = [e for e in events if e["event"] == "chunk"]
    assert len(chunks) == 2, [(e["event"], e.get("status")) for e in events]
    assert [c["seq"] for c in chunks] == [0, 1]
    assert chunks[1]["t_s"][0] == pytest.approx(0.1)
    assert events[-1]["event"] == "status" and events[-1]["status"] == "completed"


def run_with_subscriber(world: World, viewer: TestClient) -> list[dict[str, Any]]:
    events: list[dict[str, Any]] = []
    th = threading.Thread(target=collect, args=(viewer, world.ids["run"], events), daemon=True)
    th.start()
    drive_run(world, world.ids["run"], wait_for=events)
    th.join(15)
    assert not th.is_alive(), "the stream did not end with the run"
    return events


def test_in_process_live_stream(world: World) -> None:
    check_events(run_with_subscriber(world, world.client("clinician")))


def _redis_available() -> bool:
    try:
        import redis

        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=0.5).ping()
        return True
    except Exception:
        return False


@pytest.mark.slow
@pytest.mark.skipif(not _redis_available(), reason="Redis not reachable")
def test_live_stream_through_redis_between_two_app_processes(
        world: World, migrated_url: str, db: Any, tmp_path: Path) -> None:
    """The bridge talks to one app, the browser to another: Redis carries the samples."""
    settings = Settings(DATABASE_URL=migrated_url, REDIS_URL=REDIS_URL, SECRET_KEY="t",
                        NMES_DATA_DIR=str(tmp_path))
    publisher: FastAPI = create_app(settings)
    subscriber: FastAPI = create_app(settings)
    try:
        world.clients["device"] = TestClient(
            publisher, headers={"Authorization": f"Bearer {world.tokens['device']}"})
        from backend.models import User

        viewer = user_client(subscriber, db, db.get(User, world.ids["clinician"]))
        db.commit()
        check_events(run_with_subscriber(world, viewer))
    finally:
        for a in (publisher, subscriber):
            a.state.live.close()
            a.state.engine.dispose()


def test_the_page_learns_when_the_device_has_taken_the_stop(world: World) -> None:
    rid, dev, clin = world.ids["run"], world.client("device"), world.client("clinician")
    events: list[dict[str, Any]] = []
    th = threading.Thread(target=collect, args=(clin, rid, events), daemon=True)
    th.start()
    assert dev.get("/api/v1/device/runs/next").json()["run_id"] == rid
    deadline = time.monotonic() + 5
    while not events and time.monotonic() < deadline:  # the subscriber is connected
        time.sleep(0.02)
    time.sleep(0.2)
    assert dev.post(f"/api/v1/device/runs/{rid}/started", json={}).status_code == 200
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/0",
                   json=chunk_body(0.0, 20)).status_code == 201
    assert clin.post(f"/api/v1/runs/{rid}/stop").status_code == 200
    command = dev.get(f"/api/v1/device/runs/{rid}/commands", params={"wait_s": 5}).json()
    assert command["stop"] is True and command["cause"] == "browser_stop"
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json={
        "status": "stopped", "stop_cause": "browser_stop", "stop_t_s": 0.1, "n_chunks": 1,
        "n_samples": 20}).status_code == 200
    th.join(15)
    assert not th.is_alive(), "the stream did not end with the run"
    delivered = [e for e in events if e["event"] == "stop_delivered"]
    assert [e["stop_cause"] for e in delivered] == ["browser_stop"], [e["event"] for e in events]
    assert events[-1]["event"] == "status" and events[-1]["status"] == "stopped"
