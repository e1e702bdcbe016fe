"""The session state machine (SPEC section 2) through the API."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from nmes.control import STIMULATOR_PW_LIMIT_US
from nmes.protocols import PW_UPPER_HEADROOM_FRACTION, PW_UPPER_HEADROOM_US, session_pw_upper_us
from tests.api.world import World, chunk_body

GAINS = {"alpha1": 1.0, "alpha2": 2.0, "ks": 30.0, "beta": 5.0}


def run_on_device(world: World, n_samples: int = 400, ts_s: float = 0.02) -> int:
    """Claim, start, upload and finish the next confirmed run; returns its id."""
    dev = world.client("device")
    plan = dev.get("/api/v1/device/runs/next").json()
    rid = plan["run_id"]
    dev.post(f"/api/v1/device/runs/{rid}/started", json={})
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0",
                json=chunk_body(0.0, n_samples, ts_s=ts_s, pw_us=plan["pw0_us"] or 120.0))
    assert r.status_code == 201, r.text
    r = dev.post(f"/api/v1/device/runs/{rid}/finish",
                 json={"status": "completed", "n_chunks": 1, "n_samples": n_samples})
    assert r.json()["status"] == "completed", r.text
    return int(rid)


def page_data(html: str) -> dict[str, Any]:
    """The JSON a wizard page hands its script (``<script id="page-data">``)."""
    start = html.index('id="page-data">') + len('id="page-data">')
    return json.loads(html[start:html.index("</script>", start)])


def post(client: TestClient, url: str, body: dict[str, Any] | None = None,
         status: int = 200) -> dict[str, Any]:
    r = client.post(url, json=body or {})
    assert r.status_code == status, r.text
    return r.json()  # type: ignore[no-any-return]


@pytest.mark.slow
def test_full_first_session_then_second_skips_identification(world: World) -> None:
    clin, sid = world.client("clinician"), world.ids["session"]
    base = f"/api/v1/sessions/{sid}"
    # out of order: identification before rho -> 409 naming the next step
    r = clin.post(f"{base}/identification/complete")
    assert r.status_code == 409 and r.json()["next_step"] == "rho_tests"
    assert "rho" in r.json()["detail"]
    run_on_device(world, n_samples=150)  # the 4 s rho test of the fixture
    s = post(clin, f"{base}/rho", {"rho_min_us": 120, "rho_max_us": 250, "pw_upper_us": 240})
    assert s["session"]["state"] == "identification" and s["advice"] is None
    r = clin.post(f"{base}/identification/complete")
    assert r.status_code == 409 and "no finished identification run" in r.json()["detail"]
    ident = post(clin, f"{base}/runs", {"kind": "identification", "seed": 7}, 201)
    assert ident["rho_min_us"] == 120 and ident["rho_max_us"] == 240
    assert ident["duration_s"] == 60 and ident["ts_s"] == 0.02
    post(clin, f"/api/v1/runs/{ident['id']}/confirm")
    run_on_device(world, n_samples=3000)
    assert post(clin, f"{base}/identification/complete")["state"] == "tuning"
    r = clin.post(f"{base}/runs", json={"kind": "controlled", "reference": "sine",
                                        "gains_source": "empirical", "gains": GAINS})
    assert r.status_code == 409 and r.json()["next_step"] == "tuning"
    tr = post(clin, f"{base}/tuning-results", {"reference": "sine", "candidates": [
        {"gains": GAINS, "cost": 3.1}, {"gains": {**GAINS, "ks": 40.0}, "cost": 3.5}]}, 201)
    post(clin, f"/api/v1/tuning-results/{tr['id']}/choose", {"candidate_index": 1})
    assert post(clin, f"{base}/tuning/complete")["state"] == "controlled"
    tuned = post(clin, f"{base}/runs", {"kind": "controlled", "reference": "sine"}, 201)
    assert tuned["ks"] == 40.0 and tuned["gains_source"] == "tuned" and tuned["pw0_us"] == 120
    assert tuned["ts_s"] == 0.005 and tuned["pw_upper_us"] == 240
    r = clin.post(f"{base}/runs", json={"kind": "controlled", "reference": "step",
                                        "gains_source": "empirical", "gains": GAINS})
    assert r.status_code == 409 and "not finished" in r.json()["detail"]
    post(clin, f"/api/v1/runs/{tuned['id']}/confirm")
    rid = run_on_device(world, n_samples=2000, ts_s=0.005)
    m = clin.get(f"/api/v1/runs/{rid}/metrics").json()["metrics"]
    assert m["reference"] == "sine" and m["duration_s"] > 9.9
    assert post(clin, f"{base}/close")["state"] == "closed"
    # training set: identification + tuned run, not the rho test
    train = clin.get(f"/api/v1/patients/{world.ids['patient']}/training-runs").json()
    assert [r["kind"] for r in train] == ["identification", "controlled"]
    # second session: motor point offered, identification skipped
    s2 = post(clin, f"/api/v1/patients/{world.ids['patient']}/sessions", {}, 201)
    detail = clin.get(f"/api/v1/sessions/{s2['id']}").json()
    assert detail["number"] == 2
    assert detail["defaults"]["previous_motor_point"]["description"] == "vastus medialis"
    assert detail["defaults"]["needs_identification"] is False
    b2 = f"/api/v1/sessions/{s2['id']}"
    post(clin, f"{b2}/setup", {"current_ma": 80, "resting_angle_deg": 2.0,
                               "device_id": world.ids["device"]})
    post(clin, f"{b2}/motor-point", {"description": "same spot"})
    s = post(clin, f"{b2}/rho", {"rho_min_us": 130, "rho_max_us": 380})
    assert s["session"]["state"] == "tuning" and "raising the current" in s["advice"]
    # no bound given: the study's rule (1.15 x 380 + 20 = 457 us, capped at the stimulator)
    assert s["session"]["pw_upper_us"] == session_pw_upper_us(380) == STIMULATOR_PW_LIMIT_US


def test_the_clinics_default_bound_is_the_studys(world: World) -> None:
    """The rho form's pre-filled bound and the API's default are nmes.protocols'
    session_pw_upper_us, the rule the in-silico study runs; a clinician's bound is kept."""
    clin, sid = world.client("clinician"), world.ids["session"]
    post(clin, f"/api/v1/runs/{world.ids['run']}/stop")
    page = clin.get(f"/sessions/{sid}/rho")
    assert page.status_code == 200
    assert 'id="pw_upper_us"' in page.text and "rho_max + 15 % + 20 µs" in page.text
    data = page_data(page.text)
    assert data["pw_upper_rule"] == {"headroom_fraction": PW_UPPER_HEADROOM_FRACTION,
                                     "headroom_us": PW_UPPER_HEADROOM_US,
                                     "limit_us": STIMULATOR_PW_LIMIT_US}
    s = post(clin, f"/api/v1/sessions/{sid}/rho", {"rho_min_us": 120, "rho_max_us": 231})
    assert s["session"]["pw_upper_us"] == session_pw_upper_us(231) == 286  # 265.65 + 20, half up


def test_a_clinicians_bound_is_stored_as_given(world: World) -> None:
    clin, sid = world.client("clinician"), world.ids["session"]
    post(clin, f"/api/v1/runs/{world.ids['run']}/stop")
    s = post(clin, f"/api/v1/sessions/{sid}/rho",
             {"rho_min_us": 120, "rho_max_us": 231, "pw_upper_us": 240})
    assert s["session"]["pw_upper_us"] == 240


def test_only_one_open_session_per_patient(world: World) -> None:
    r = world.client("clinician").post(f"/api/v1/patients/{world.ids['patient']}/sessions",
                                       json={})
    assert r.status_code == 409 and "still open" in r.json()["detail"]


def test_setup_rejects_a_device_of_another_clinic(world: World) -> None:
    clin = world.client("clinician")
    p = post(clin, "/api/v1/patients", {"code": "H2", "condition": "healthy"}, 201)
    s = post(clin, f"/api/v1/patients/{p['id']}/sessions", {}, 201)
    r = clin.post(f"/api/v1/sessions/{s['id']}/setup", json={
        "current_ma": 80, "resting_angle_deg": 0, "device_id": world.ids["other_device"]})
    assert r.status_code == 422 and "not a device of the patient's clinic" in r.text
    assert clin.get(f"/api/v1/sessions/{s['id']}").json()["state"] == "setup"


def test_rho_values_are_checked(world: World) -> None:
    clin, sid = world.client("clinician"), world.ids["session"]
    r = clin.post(f"/api/v1/sessions/{sid}/rho", json={"rho_min_us": 100, "rho_max_us": 200})
    assert r.status_code == 409 and "not finished" in r.json()["detail"]  # the confirmed run
    assert post(clin, f"/api/v1/runs/{world.ids['run']}/stop")["status"] == "cancelled"
    r = clin.post(f"/api/v1/sessions/{sid}/rho", json={"rho_min_us": 250, "rho_max_us": 120})
    assert r.status_code == 422 and "rho_min_us < rho_max_us" in r.json()["detail"]
    r = clin.post(f"/api/v1/sessions/{sid}/rho", json={"rho_min_us": 100, "rho_max_us": 500})
    assert r.status_code == 422


def test_jobs_queue_and_cancel(world: World, recordings_dir: Path) -> None:
    clin, pid = world.client("clinician"), world.ids["patient"]
    r = clin.post(f"/api/v1/patients/{pid}/jobs", json={"kind": "train_model"})
    assert r.status_code == 422 and "no training data yet" in r.json()["detail"]
    for bad in ({"seed": "x"}, {"config": {"hidden_units": 10**9}}, {"iga": {}},
                {"run_ids": ["a"]}, {"preset": "forever"}):
        r = clin.post(f"/api/v1/patients/{pid}/jobs", json={"kind": "train_model",
                                                            "params": bad})
        assert r.status_code == 422, (bad, r.text)
    path = recordings_dir / "P1_s1_sine_iga.csv"
    post(clin, f"/api/v1/patients/{pid}/import",
         {"csv": path.read_text(), "name": path.name, "role": "tuned"}, 201)
    job = post(clin, f"/api/v1/patients/{pid}/jobs", {"kind": "train_model"}, 201)
    again = post(clin, f"/api/v1/patients/{pid}/jobs", {"kind": "train_model"}, 201)
    assert again["id"] == job["id"]  # the same work queued twice is one job
    assert job["state"] == "queued" and job["requested_by_id"] == world.ids["clinician"]
    cancelled = post(clin, f"/api/v1/jobs/{job['id']}/cancel")
    assert cancelled["state"] == "cancelled" and cancelled["cancel_requested"] is True
    assert clin.post(f"/api/v1/jobs/{job['id']}/cancel").status_code == 409
