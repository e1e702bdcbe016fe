"""A first session of a virtual SCI patient through the APIs alone (issue 5).

The real stack of :mod:`tests.browser.stack` (uvicorn on a temp SQLite database, ``nmes
worker``, ``nmes bridge --simulated sci``) is driven with httpx in the order the wizard's ES
modules call the API: rho tests, rho values, identification, the training + tuning job that
the stored identification run queues, the choice of gains, four controlled runs (sine/step x
tuned/empirical), close. The run durations are shortened where the API allows it.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from backend.auth import CSRF_COOKIE
from nmes.protocols import RhoSearch, session_pw_upper_us
from nmes.study.cohort import empirical_gains
from tests.browser.stack import FLOW_BRIDGE_ARGS, PASSWORD, Stack

pytestmark = pytest.mark.slow
RUN_TIMEOUT_S = 120.0
JOB_TIMEOUT_S = 600.0
# the SCI protocol's durations: with 10 s controlled runs the simulated SCI leg never reached
# the step's tracking band (NC, no metric values to check); ~4 min in all
IDENTIFICATION_S = 40.0
CONTROLLED_S = 30.0
RHO_MAX_STEPS = 8  # bounds the number of 4 s step tests
FINISHED = ("completed", "stopped")
CONTROLLED_PLAN = [("sine", "tuned"), ("sine", "empirical"), ("step", "tuned"),
                   ("step", "empirical")]


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Server + worker + simulated SCI bridge on a fresh database."""
    st = Stack(tmp_path_factory.mktemp("e2e-stack"))
    st.migrate_and_seed()
    st.start_server()
    st.start_worker()
    st.start_bridge(preset="sci", seed=3, extra_args=FLOW_BRIDGE_ARGS)
    yield st
    st.stop()


def login(stack: Stack, username: str) -> httpx.Client:
    """A client with the session cookie and the CSRF header taken from the CSRF cookie."""
    client = httpx.Client(base_url=stack.url, timeout=30)
    r = client.post("/api/v1/auth/login", json={"username": username, "password": PASSWORD})
    assert r.status_code == 200, r.text
    client.headers["X-CSRF-Token"] = client.cookies[CSRF_COOKIE]
    return client


def call(client: httpx.Client, method: str, url: str, body: dict[str, Any] | None = None,
         status: int = 200) -> Any:
    """One API call that must answer ``status``; returns the JSON body."""
    r = client.request(method, url, json=body) if method != "GET" else client.get(url)
    assert r.status_code == status, f"{method} {url}: {r.status_code} {r.text}"
    return r.json()


def wait_for(stack: Stack, what: str, timeout_s: float, poll: Any) -> Any:
    """Poll until ``poll()`` returns something truthy (the bridge and worker logs on failure)."""
    deadline = time.monotonic() + timeout_s
    while True:
        out = poll()
        if out:
            return out
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}\nbridge:\n{stack.log('bridge')[-3000:]}"
                        f"\nworker:\n{stack.log('worker')[-3000:]}")
        time.sleep(0.3)


def run(stack: Stack, c: httpx.Client, sid: int, plan: dict[str, Any]) -> dict[str, Any]:
    """Plan, confirm and wait until the bridge has finished the run (chunks stored)."""
    planned = call(c, "POST", f"/api/v1/sessions/{sid}/runs", plan, 201)
    assert planned["status"] == "planned"
    call(c, "POST", f"/api/v1/runs/{planned['id']}/confirm")

    def finished() -> dict[str, Any] | None:
        r = call(c, "GET", f"/api/v1/runs/{planned['id']}")
        assert r["status"] != "cancelled", r
        return r if r["status"] in FINISHED else None

    done: dict[str, Any] = wait_for(stack, f"run {planned['id']} ({plan})", RUN_TIMEOUT_S,
                                    finished)
    # a stopped run must say why (SPEC: every stop has a recorded cause)
    assert done["status"] == "completed" or done["stop_cause"], done
    return done


def rho_tests(stack: Stack, c: httpx.Client, sid: int) -> tuple[float, float]:
    """Single 4 s step tests at the PWs the rho search asks for; returns (rho_min, rho_max)."""
    search = RhoSearch(condition="sci", max_steps=RHO_MAX_STEPS)
    while (pw := search.next_pw_us()) is not None:
        r = run(stack, c, sid, {"kind": "rho_test", "mode": "single", "pw_us": pw})
        steps = r["rho_result"]["steps"]
        assert [s["pw_us"] for s in steps] == [pw], r["rho_result"]
        search.record(pw, steps[0]["angle_deg"])
    res = search.result
    return res.rho_min_us, res.rho_max_us


def test_first_session_of_a_virtual_sci_patient(stack: Stack) -> None:
    c = login(stack, "clin_a")
    patient = call(c, "POST", "/api/v1/patients",
                   {"code": "E2E1", "condition": "sci", "injury_level": "T10"}, 201)
    pid = patient["id"]
    sid = call(c, "POST", f"/api/v1/patients/{pid}/sessions", {}, 201)["id"]
    base = f"/api/v1/sessions/{sid}"
    call(c, "POST", f"{base}/setup", {"current_ma": 120, "resting_angle_deg": 0,
                                      "device_id": stack.ids["device"]})
    call(c, "POST", f"{base}/motor-point", {"description": "vastus medialis", "threshold_ma": 35})

    rho_min, rho_max = rho_tests(stack, c, sid)
    upper = session_pw_upper_us(rho_max)
    s = call(c, "POST", f"{base}/rho", {"rho_min_us": rho_min, "rho_max_us": rho_max,
                                        "pw_upper_us": upper})
    assert s["session"]["state"] == "identification"

    ident = run(stack, c, sid, {"kind": "identification", "duration_s": IDENTIFICATION_S,
                                "seed": 5})
    assert ident["n_samples"] > 0
    assert call(c, "POST", f"{base}/identification/complete")["state"] == "tuning"
    # storing the identification run queued the training + tuning of both references
    jobs = [j for j in call(c, "GET", f"/api/v1/patients/{pid}/jobs")
            if j["kind"] == "prepare_next_session" and j["session_id"] == sid]
    assert len(jobs) == 1 and jobs[0]["params"]["target"] == "current", jobs

    def job_done() -> dict[str, Any] | None:
        j = call(c, "GET", f"/api/v1/jobs/{jobs[0]['id']}")
        assert j["state"] not in ("failed", "cancelled"), j
        return j if j["state"] == "succeeded" else None

    job = wait_for(stack, f"job {jobs[0]['id']}", JOB_TIMEOUT_S, job_done)

    tunings = call(c, "GET", f"{base}/tuning-results")
    assert sorted(t["reference"] for t in tunings) == ["sine", "step"]
    picks = {}
    for tr in tunings:
        assert tr["job_id"] == job["id"] and tr["model_version_id"] == \
            job["result"]["model_version_id"]
        picks[tr["reference"]] = min(1, len(tr["candidates"]) - 1)  # not always the first
        call(c, "POST", f"/api/v1/tuning-results/{tr['id']}/choose",
             {"candidate_index": picks[tr["reference"]]})
    assert call(c, "POST", f"{base}/tuning/complete", {})["state"] == "controlled"

    emp = empirical_gains(0)
    emp_gains = {"alpha1": emp.alpha1, "alpha2": emp.alpha2, "ks": emp.ks, "beta": emp.beta}
    for reference, source in CONTROLLED_PLAN:
        plan: dict[str, Any] = {"kind": "controlled", "reference": reference,
                                "gains_source": source, "duration_s": CONTROLLED_S}
        if source == "empirical":
            plan["gains"] = emp_gains
        run(stack, c, sid, plan)
    assert call(c, "POST", f"{base}/close", {})["state"] == "closed"

    # what is stored: lineage, chosen gains, runs and their metrics
    model = call(c, "GET", f"/api/v1/models/{job['result']['model_version_id']}")
    assert model["patient_id"] == pid and model["run_ids"] == [ident["id"]]
    assert model["job_id"] == job["id"]
    chosen = {}
    for tr in call(c, "GET", f"{base}/tuning-results"):
        i = picks[tr["reference"]]
        assert tr["chosen_index"] == i
        assert tr["chosen_gains"] == tr["candidates"][i]["gains"]
        chosen[tr["reference"]] = tr
    runs = call(c, "GET", f"{base}/runs")
    assert all(r["status"] in FINISHED and (r["status"] == "completed" or r["stop_cause"])
               for r in runs), [(r["id"], r["status"], r["stop_cause"]) for r in runs]
    controlled = [r for r in runs if r["kind"] == "controlled"]
    assert [(r["reference"], r["gains_source"]) for r in controlled] == CONTROLLED_PLAN
    for r in controlled:
        g = {k: r[k] for k in ("alpha1", "alpha2", "ks", "beta")}
        if r["gains_source"] == "tuned":
            assert r["tuning_result_id"] == chosen[r["reference"]]["id"]
            assert g == pytest.approx(chosen[r["reference"]]["chosen_gains"])
        else:
            assert g == pytest.approx(emp_gains)
        assert r["pw0_us"] == rho_min and r["pw_upper_us"] == upper
        m = call(c, "GET", f"/api/v1/runs/{r['id']}/metrics")["metrics"]
        assert m is not None and m["reference"] == r["reference"], m
        assert m["duration_s"] > 0.5 * CONTROLLED_S or r["status"] == "stopped", m
        # NC (never in the band): no TEC and no RMSE; else 0 <= TEC <= run length, RMSE >= 0
        assert (m["tec_s"] is None) == (m["rmse_deg"] is None), m
        if m["tec_s"] is not None:
            assert 0 <= m["tec_s"] <= m["duration_s"] + 1e-6 and m["rmse_deg"] >= 0, m
        if r["reference"] == "step" and m["tec_s"] is not None:
            mean_deg, std_deg = m["avstd_op_deg"]
            # a spread of angles in the knee's range (180 deg at most) is at most 90 deg
            assert 0 <= std_deg <= 90 and -90 <= mean_deg <= 180, m
        elif r["reference"] == "sine":
            assert m["avstd_op_deg"] is None, m
        print(f"run {r['id']} {r['reference']}/{r['gains_source']} {r['status']}: "
              f"rmse {m['rmse_deg']} deg, tec {m['tec_s']} s, avstd {m.get('avstd_op_deg')}")
