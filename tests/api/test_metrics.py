"""Prometheus metrics: what they count, and who may read them."""

from __future__ import annotations

import re
from pathlib import Path

from fastapi.testclient import TestClient

from backend.app import create_app
from backend.settings import Settings
from tests.api.world import World, chunk_body, claim_and_start


def value(text: str, name: str) -> float:
    """The value of one sample line of the exposition (``name`` with its labels)."""
    m = re.search(rf"^{re.escape(name)} ([0-9.e+-]+)$", text, re.MULTILINE)
    assert m is not None, f"{name} not in the metrics"
    return float(m.group(1))


def test_metrics_count_samples_runs_and_missed_deadlines(world: World) -> None:
    admin = world.client("admin")
    before = admin.get("/metrics").text
    ingested0 = value(before, "nmes_samples_ingested_total")
    missed0 = value(before, "nmes_bridge_missed_deadlines_total")
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.0, 50))
    dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.0, 50))  # a retry
    during = admin.get("/metrics")
    assert during.status_code == 200 and during.headers["content-type"].startswith("text/plain")
    assert value(during.text, "nmes_samples_ingested_total") - ingested0 == 50
    assert value(during.text, 'nmes_runs{state="running"}') == 1
    assert "nmes_chunk_upload_seconds_bucket" in during.text
    assert 'nmes_long_polls_open{kind="commands"}' in during.text or \
        "nmes_long_polls_open" in during.text
    fin = {"status": "completed", "n_chunks": 1, "n_samples": 50,
           "timing": {"missed_deadlines": 3}}
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json=fin).status_code == 200
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json=fin).status_code == 200
    after = admin.get("/metrics").text
    assert value(after, "nmes_bridge_missed_deadlines_total") - missed0 == 3
    assert value(after, 'nmes_runs{state="completed"}') == 1


def test_metrics_are_not_anonymous(world: World, migrated_url: str, tmp_path: Path) -> None:
    assert world.client("anon").get("/metrics").status_code == 401
    assert world.client("device").get("/metrics").status_code == 403
    assert world.client("clinician").get("/metrics").status_code == 403
    app = create_app(Settings(DATABASE_URL=migrated_url, SECRET_KEY="t" * 40,
                              NMES_METRICS_TOKEN="scrape-token-1", NMES_DATA_DIR=str(tmp_path)))
    try:
        scraper = TestClient(app)
        ok = scraper.get("/metrics", headers={"Authorization": "Bearer scrape-token-1"})
        assert ok.status_code == 200 and "nmes_runs" in ok.text
        bad = scraper.get("/metrics", headers={"Authorization": "Bearer wrong"})
        assert bad.status_code == 401
    finally:
        app.state.live.close()
        app.state.engine.dispose()
