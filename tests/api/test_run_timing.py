"""Runs that tell the truth about timing (issue 24): more than 0.1 % of missed ticks marks a
run in the API and on the pages."""

from __future__ import annotations

import pytest

from backend.services.run_text import MISSED_TICKS_MAX_FRACTION, timing_flag
from tests.api.world import World, chunk_body


@pytest.mark.parametrize(("missed", "ticks", "flagged"), [
    (0, 6000, False), (6, 6000, False), (7, 6000, True), (43, 6000, True), (3, 0, False)])
def test_the_mark_is_above_a_tenth_of_a_percent(missed: int, ticks: int, flagged: bool) -> None:
    flag = timing_flag({"missed_deadlines": missed, "tick_p99_ms": 1.2, "jitter_ms": 9.5}, ticks)
    assert (flag is not None) == flagged
    if flag is not None:
        assert flag["fraction"] == missed / ticks > MISSED_TICKS_MAX_FRACTION
        assert f"missed {missed} of {ticks} ticks" in flag["text"] and "9.5 ms late" in flag["text"]


def _finish(world: World, missed: int) -> int:
    dev = world.client("device")
    plan = dev.get("/api/v1/device/runs/next").json()
    rid = plan["run_id"]
    dev.post(f"/api/v1/device/runs/{rid}/started", json={})
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.0, 200, ts_s=0.02))
    assert r.status_code == 201, r.text
    r = dev.post(f"/api/v1/device/runs/{rid}/finish", json={
        "status": "completed", "n_chunks": 1, "n_samples": 200,
        "timing": {"tick_p50_ms": 0.4, "tick_p99_ms": 1.1, "jitter_ms": 12.0,
                   "missed_deadlines": missed}})
    assert r.status_code == 200, r.text
    return int(rid)


def test_a_run_with_missed_ticks_is_marked_in_the_api_and_on_the_page(world: World) -> None:
    rid = _finish(world, missed=3)  # 1.5 % of 200 ticks
    clin = world.client("clinician")
    run = clin.get(f"/api/v1/runs/{rid}").json()
    assert run["status"] == "completed" and run["timing_flag"]["missed_deadlines"] == 3
    assert run["timing_flag"]["ticks"] == 200
    page = clin.get(f"/sessions/{world.ids['session']}/rho")
    assert page.status_code == 200
    report = clin.get(f"/sessions/{world.ids['session']}/report")
    assert report.status_code == 200 and f'data-timing-flag="{rid}"' in report.text
    assert "3 of 200 ticks missed" in report.text


def test_a_run_on_time_is_not_marked(world: World) -> None:
    rid = _finish(world, missed=0)
    assert world.client("clinician").get(f"/api/v1/runs/{rid}").json()["timing_flag"] is None
