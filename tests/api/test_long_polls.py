"""Long polls wake on notifications (in process, or through Redis between two app processes),
read the database only on a wake-up or the slow safety interval, and are limited per device."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import event

from backend.app import create_app
from backend.models import User
from backend.notify import RedisNotifier
from backend.routers import device as device_router
from backend.routers.device import MAX_POLLS_PER_DEVICE, SAFETY_CHECK_S
from backend.settings import Settings
from tests.api.test_live import REDIS_URL, _redis_available
from tests.api.world import World, claim_and_start, user_client


@contextmanager
def counting_run_reads(app: FastAPI) -> Iterator[list[str]]:
    """Every SELECT of the runs table the app's engine sends while the context is open."""
    seen: list[str] = []

    def count(_conn: Any, _cursor: Any, statement: str, *_: Any) -> None:
        if statement.lstrip().upper().startswith("SELECT") and "FROM runs" in statement:
            seen.append(statement)

    event.listen(app.state.engine, "before_cursor_execute", count)
    try:
        yield seen
    finally:
        event.remove(app.state.engine, "before_cursor_execute", count)


def poll_in_thread(client: TestClient, path: str, wait_s: float) -> tuple[threading.Thread,
                                                                        dict[str, Any]]:
    """Start a long poll; its answer and the time it came land in the dict."""
    out: dict[str, Any] = {}

    def go() -> None:
        out["r"] = client.get(path, params={"wait_s": wait_s})
        out["t"] = time.monotonic()

    th = threading.Thread(target=go, daemon=True)
    th.start()
    return th, out


@pytest.fixture
def no_safety_check(monkeypatch: pytest.MonkeyPatch) -> None:
    """Waiting polls re-read the database only when notified (so a test sees that the
    notification, not the safety interval, woke them)."""
    monkeypatch.setattr(device_router, "SAFETY_CHECK_S", 60.0)


def wait_open_polls(app: FastAPI, device_id: int, n: int) -> None:
    """Until ``n`` polls of the device are open in the app (the poll slots' count)."""
    deadline = time.monotonic() + 10
    while app.state.open_polls.get(device_id, 0) != n:
        assert time.monotonic() < deadline, app.state.open_polls
        time.sleep(0.01)


@pytest.mark.slow
def test_an_idle_commands_poll_reads_the_run_only_at_the_safety_interval(world: World) -> None:
    rid = claim_and_start(world)["run_id"]
    wait_s = 3.0
    with counting_run_reads(world.app) as reads:
        r = world.client("device").get(f"/api/v1/device/runs/{rid}/commands",
                                       params={"wait_s": wait_s})
    assert r.status_code == 200 and r.json()["stop"] is False
    # polling every 20 ms read it ~150 times; events: the first read, one per safety interval,
    # and the dependency's load of the run
    assert len(reads) <= wait_s / SAFETY_CHECK_S + 3, len(reads)


def test_a_confirmed_run_wakes_the_claim_poll(world: World, no_safety_check: None) -> None:
    dev, clin = world.client("device"), world.client("clinician")
    assert clin.post(f"/api/v1/runs/{world.ids['run']}/stop").json()["status"] == "cancelled"
    r = clin.post(f"/api/v1/sessions/{world.ids['session']}/runs",
                  json={"kind": "rho_test", "mode": "single", "pw_us": 120})
    new_id = r.json()["id"]
    th, out = poll_in_thread(dev, "/api/v1/device/runs/next", 20.0)
    wait_open_polls(world.app, world.ids["device"], 1)
    t_confirm = time.monotonic()
    assert clin.post(f"/api/v1/runs/{new_id}/confirm").status_code == 200
    th.join(30)
    assert out["r"].status_code == 200 and out["r"].json()["run_id"] == new_id
    assert out["t"] - t_confirm < 15.0  # before the 20 s poll ran out: the notification woke it


def test_polls_per_device_are_limited(world: World, no_safety_check: None) -> None:
    rid = claim_and_start(world)["run_id"]
    dev, device_id = world.client("device"), world.ids["device"]
    path = f"/api/v1/device/runs/{rid}/commands"
    polls = [poll_in_thread(dev, path, 30.0) for _ in range(MAX_POLLS_PER_DEVICE)]
    wait_open_polls(world.app, device_id, MAX_POLLS_PER_DEVICE)
    r = dev.get(path, params={"wait_s": 1})
    assert r.status_code == 429 and "long polls open" in r.json()["detail"]
    other = world.client("other_device").get("/api/v1/device/runs/next", params={"wait_s": 0})
    assert other.status_code == 204  # another device is not affected
    assert world.client("clinician").post(f"/api/v1/runs/{rid}/stop").status_code == 200
    for th, out in polls:  # the stop wakes every open poll
        th.join(20)
        assert out["r"].json()["stop"] is True
    wait_open_polls(world.app, device_id, 0)


@pytest.mark.slow
@pytest.mark.skipif(not _redis_available(), reason="Redis not reachable")
def test_a_stop_in_one_process_wakes_the_poll_in_another(world: World, migrated_url: str,
                                                         db: Any, no_safety_check: None,
                                                         tmp_path: Path) -> None:
    """The bridge's poll is held by one app process, the browser's stop reaches another:
    the notification goes through Redis."""
    settings = Settings(DATABASE_URL=migrated_url, REDIS_URL=REDIS_URL, SECRET_KEY="t",
                        NMES_DATA_DIR=str(tmp_path))
    device_app: FastAPI = create_app(settings)
    browser_app: FastAPI = create_app(settings)
    try:
        rid = claim_and_start(world)["run_id"]
        dev = TestClient(device_app, headers={"Authorization": f"Bearer {world.tokens['device']}"})
        browser = user_client(browser_app, db, db.get(User, world.ids["clinician"]))
        db.commit()
        with counting_run_reads(device_app) as reads:
            th, out = poll_in_thread(dev, f"/api/v1/device/runs/{rid}/commands",
                                     device_router.MAX_WAIT_S)
            wait_open_polls(device_app, world.ids["device"], 1)
            notifier = device_app.state.notifier
            assert isinstance(notifier, RedisNotifier)
            assert notifier.subscribed.wait(10), "Redis never confirmed the subscription"
            assert browser.post(f"/api/v1/runs/{rid}/stop").status_code == 200
            # the poll waits up to MAX_WAIT_S (30 s): back within 15 only if Redis woke it
            th.join(15)
            assert not th.is_alive(), "the poll in the other process did not wake on the stop"
        assert out["r"].json()["stop"] is True and out["r"].json()["cause"] == "browser_stop"
        assert len(reads) <= 3, len(reads)  # the dependency's load, the first read, the wake
    finally:
        for a in (device_app, browser_app):
            a.state.live.close()
            a.state.engine.dispose()
