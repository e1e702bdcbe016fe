"""The server's rest between runs (issue 24): a clinic setting, a 409 naming the time left, an
audited override; and the session's guide in the JSON API."""

from __future__ import annotations

from typing import Any

from nmes import paper
from tests.api.test_sessions import post, run_on_device
from tests.api.world import World


def _set_rest(world: World, rest_s: float) -> dict[str, Any]:
    r = world.client("admin").patch(f"/api/v1/clinics/{world.ids['clinic_a']}",
                                    json={"rest_between_runs_s": rest_s})
    assert r.status_code == 200, r.text
    return r.json()  # type: ignore[no-any-return]


def _to_identification(world: World) -> str:
    """Run the fixture's rho step and record rho: the session waits for its identification."""
    clin, sid = world.client("clinician"), world.ids["session"]
    run_on_device(world, n_samples=150)
    post(clin, f"/api/v1/sessions/{sid}/rho", {"rho_min_us": 120, "rho_max_us": 250})
    return f"/api/v1/sessions/{sid}"


def test_a_run_waits_for_the_clinics_rest_and_an_override_is_audited(world: World) -> None:
    assert _set_rest(world, 180.0)["rest_between_runs_s"] == 180.0
    clin = world.client("clinician")
    base = _to_identification(world)
    guide = clin.get(base).json()["guide"]
    # the rho step ran 150 samples of 0.02 s, 3 s of its 4 s: three quarters of the rest
    assert guide["rest"]["rest_s"] == 180.0 and 125.0 < guide["rest"]["rest_left_s"] <= 135.0
    r = clin.post(f"{base}/runs", json={"kind": "identification", "seed": 7})
    assert r.status_code == 409, r.text
    body = r.json()
    assert "rests 180 s between runs" in body["detail"] and "rest_override_reason" in body["detail"]
    assert 125.0 < body["rest_left_s"] <= 135.0 and body["last_run_id"] == world.ids["run"]
    assert clin.get(f"{base}/runs").json()[-1]["id"] == world.ids["run"]  # nothing planned
    r = clin.post(f"{base}/runs", json={"kind": "identification", "seed": 7,
                                        "rest_override_reason": ""})
    assert r.status_code == 422  # an empty reason is no reason
    reason = "rested during the motor point search"
    run = post(clin, f"{base}/runs", {"kind": "identification", "seed": 7,
                                      "rest_override_reason": reason}, 201)
    assert run["kind"] == "identification"
    entries = world.client("admin").get("/api/v1/audit", params={"action": "override_rest"})
    assert entries.status_code == 200, entries.text
    [entry] = entries.json()
    assert entry["detail"]["reason"] == reason and entry["detail"]["rest_s"] == 180.0
    assert entry["actor_name"] == "clin_a"


def test_a_rested_session_plans_without_a_reason(world: World) -> None:
    _set_rest(world, 0.0)
    base = _to_identification(world)
    assert world.client("clinician").get(base).json()["guide"]["rest"]["rest_left_s"] == 0.0
    post(world.client("clinician"), f"{base}/runs", {"kind": "identification", "seed": 7}, 201)


def test_the_rest_setting_is_checked_and_scoped(world: World) -> None:
    url = f"/api/v1/clinics/{world.ids['clinic_a']}"
    r = world.client("admin").patch(url, json={"rest_between_runs_s": 5000})
    assert r.status_code == 422 and "rest_between_runs_s" in r.text
    r = world.client("clinic_admin").patch(url, json={"rest_between_runs_s": 60})
    assert r.status_code == 403
    r = world.client("clinician").patch(url, json={"rest_between_runs_s": 60})
    assert r.status_code == 403
    clinics = world.client("admin").get("/api/v1/clinics").json()
    assert {c["id"]: c["rest_between_runs_s"] for c in clinics}[world.ids["clinic_a"]] == 0.0
    r = world.client("admin").post("/api/v1/clinics", json={"name": "Clinic C"})
    assert r.status_code == 201 and r.json()["rest_between_runs_s"] == 0.0  # the suite's env
    r = world.client("admin").post("/api/v1/clinics", json={"name": "Clinic D",
                                                            "rest_between_runs_s": 120})
    assert r.status_code == 201 and r.json()["rest_between_runs_s"] == 120.0


def test_the_guide_carries_what_the_pages_show(world: World) -> None:
    clin, sid = world.client("clinician"), world.ids["session"]
    guide = clin.get(f"/api/v1/sessions/{sid}").json()["guide"]
    assert guide["empirical_set"] == {"number": 1,
                                      "gains": paper.gains_dict(paper.EMPIRICAL_GAINS[0])}
    assert guide["rho_suggestion"] == {"rho_min_us": None, "rho_max_us": None,
                                       "pw_upper_us": None}
    assert guide["rest"]["last_run_id"] is None and guide["rest"]["rest_left_s"] == 0.0
