"""One click, one run; runs that end early: counted never, explained always, pages that stay up.

The world's session is at the rho step with one confirmed single rho step (run ``world.ids
['run']``, 150 us, 4 s at 50 Hz).
"""

from __future__ import annotations

import threading
from typing import Any

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.errors import ConflictError
from backend.models import Run, TherapySession
from backend.services import recording_store as store
from backend.services import runs
from backend.states import RUN_ACTIVE
from tests.api.world import World, chunk_body

RHO = {"kind": "rho_test", "mode": "single", "pw_us": 120, "pw_upper_us": 300}


def active_runs(db: Session, session_id: int) -> int:
    db.expire_all()
    return int(db.scalar(select(func.count()).select_from(Run).where(
        Run.session_id == session_id, Run.status.in_(RUN_ACTIVE))) or 0)


def test_a_second_plan_gets_409_naming_the_run_that_holds_the_session(world: World) -> None:
    clin, sid, rid = world.client("clinician"), world.ids["session"], world.ids["run"]
    r = clin.post(f"/api/v1/sessions/{sid}/runs", json=RHO)
    assert r.status_code == 409, r.text
    assert r.json()["run_id"] == rid and f"run {rid}" in r.json()["detail"]
    clin.post(f"/api/v1/runs/{rid}/stop").raise_for_status()  # cancelled: the session is free
    assert clin.post(f"/api/v1/sessions/{sid}/runs", json=RHO).status_code == 201


def test_concurrent_plans_of_one_session_store_one_run(world: World, db: Session,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """Two requests that both passed the 'no active run' check (a double click): the unique
    index lets one in; the other gets the 409 naming it."""
    sid = world.ids["session"]
    world.client("clinician").post(f"/api/v1/runs/{world.ids['run']}/stop").raise_for_status()
    factory = world.app.state.sessionmaker
    barrier = threading.Barrier(2)
    outcome: list[Any] = []
    checked = runs._session_ready

    def check_then_wait(*args: Any) -> None:  # both requests pass the check, then race
        checked(*args)
        barrier.wait(5)

    monkeypatch.setattr(runs, "_session_ready", check_then_wait)

    def plan() -> None:
        with factory() as own:
            session = own.get(TherapySession, sid)
            assert session is not None
            session.patient  # noqa: B018  (loaded before the race)
            try:
                run = runs.plan_run(own, session=session, kind="rho_test", created_by_id=None,
                                    params=RHO)
                own.commit()
                outcome.append(run.id)
            except ConflictError as exc:
                own.rollback()
                outcome.append(exc)

    # the check happens before the race: both threads pass it, only the index decides
    threads = [threading.Thread(target=plan) for _ in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(30)
    won = [o for o in outcome if isinstance(o, int)]
    lost = [o for o in outcome if isinstance(o, ConflictError)]
    assert len(won) == 1 and len(lost) == 1, outcome
    assert lost[0].extra["run_id"] == won[0] and f"run {won[0]}" in lost[0].detail
    assert active_runs(db, sid) == 1


def test_confirming_twice_is_one_confirmation(world: World, db: Session) -> None:
    clin, rid = world.client("clinician"), world.ids["run"]
    first = clin.post(f"/api/v1/runs/{rid}/confirm")  # the world confirmed it already
    again = clin.post(f"/api/v1/runs/{rid}/confirm")
    assert first.status_code == again.status_code == 200
    assert first.json()["confirmed_at"] == again.json()["confirmed_at"]
    world.client("device").get("/api/v1/device/runs/next").raise_for_status()
    assert clin.post(f"/api/v1/runs/{rid}/confirm").json()["status"] == "claimed"
    clin.post(f"/api/v1/runs/{rid}/stop").raise_for_status()


def finish_early(world: World, *, stop_t_s: float, cause: str = "patient_button",
                 extra: bool = True) -> int:
    """The world's rho step, claimed, 25 samples at 50 Hz (5 columns), stopped early."""
    dev, rid = world.client("device"), world.ids["run"]
    dev.get("/api/v1/device/runs/next").raise_for_status()
    dev.post(f"/api/v1/device/runs/{rid}/started", json={}).raise_for_status()
    cols = {"step": [1.0] * 25} if extra else {}
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0",
                json=chunk_body(0.0, 25, ts_s=0.02, **cols))
    assert r.status_code == 201, r.text
    r = dev.post(f"/api/v1/device/runs/{rid}/finish", json={
        "status": "stopped", "stop_cause": cause, "stop_t_s": stop_t_s, "n_chunks": 1,
        "n_samples": 25, "timing": None, "rho_result": None})
    assert r.status_code == 200, r.text
    return rid


def test_a_rho_step_that_ended_early_keeps_the_page_up_and_says_why(world: World) -> None:
    rid = finish_early(world, stop_t_s=0.48)
    page = world.client("clinician").get(f"/sessions/{world.ids['session']}/rho")
    assert page.status_code == 200, page.text[-2000:]
    assert "stopped by the patient&#39;s stop button" in page.text.lower()
    assert "incomplete, not counted" in page.text
    assert 'id="last-run-stop"' in page.text
    run = world.client("clinician").get(f"/api/v1/runs/{rid}").json()
    assert run["status"] == "stopped" and run["complete"] is False


def test_any_subset_of_columns_loads_with_the_stored_layout(world: World, db: Session) -> None:
    rid = finish_early(world, stop_t_s=0.48)
    full = store.load_columns(db, run_id=rid)
    assert list(full) == ["t_s", "ref_deg", "angle_deg", "pw_us", "step"]
    part = store.load_columns(db, run_id=rid, columns=["step", "angle_deg"])
    assert list(part) == ["step", "angle_deg"]
    assert part["angle_deg"] == pytest.approx(full["angle_deg"])
    assert part["step"] == pytest.approx([1.0] * 25)
    with pytest.raises(KeyError, match="u_us"):
        store.load_columns(db, run_id=rid, columns=["t_s", "u_us"])


@pytest.mark.parametrize(("status", "stop_t_s", "mode", "complete"), [
    ("completed", None, "single", True),
    ("stopped", 3.8, "single", True),      # 95 % of the planned 4 s
    ("stopped", 3.7, "single", False),
    ("stopped", 0.06, "single", False),
    ("stopped", 179.0, "auto", False),     # an automatic search that did not end itself
    ("cancelled", None, "single", False),
    ("running", None, "single", False),
])
def test_a_run_is_complete_only_once_it_reached_its_plan(status: str, stop_t_s: float | None,
                                                         mode: str, complete: bool) -> None:
    run = Run(status=status, stop_t_s=stop_t_s, duration_s=4.0 if mode == "single" else 180.0,
              mode=mode)
    assert run.complete is complete


@pytest.mark.slow
def test_comfort_and_notes_are_stored_per_run_and_session_and_shown(world: World) -> None:
    clin, sid = world.client("clinician"), world.ids["session"]
    rid = world.ids["run"]
    r = clin.patch(f"/api/v1/runs/{rid}/feedback", json={"comfort_0_10": 3})
    assert r.status_code == 409 and "once it has ended" in r.json()["detail"]  # confirmed
    finish_early(world, stop_t_s=0.48)
    for bad in ({"comfort_0_10": 11}, {"comfort_0_10": -1}, {"comfort_0_10": "x"},
                {"clinician_notes": "x" * 2001}, {"other": 1}):
        assert clin.patch(f"/api/v1/runs/{rid}/feedback", json=bad).status_code == 422, bad
    r = clin.patch(f"/api/v1/runs/{rid}/feedback",
                   json={"comfort_0_10": 6, "clinician_notes": "tingling at <b>120</b>"})
    assert r.status_code == 200 and r.json()["comfort_0_10"] == 6
    r = clin.patch(f"/api/v1/sessions/{sid}/feedback", json={"comfort_0_10": 2,
                                                           "clinician_notes": "tired today"})
    assert r.status_code == 200 and r.json()["clinician_notes"] == "tired today"
    assert world.client("other_clinician").patch(
        f"/api/v1/sessions/{sid}/feedback", json={"comfort_0_10": 9}).status_code == 403
    history = clin.get(f"/patients/{world.ids['patient']}/history").text
    table = history.split('id="table-comfort"')[1].split("</table>")[0]
    assert "tired today" in table and ">2<" in table
    assert "Comfort 6/10 · tingling at &lt;b&gt;120&lt;/b&gt;" in history  # escaped, stored
    report = clin.get(f"/sessions/{sid}/report")
    assert report.status_code == 200
    assert "tired today" in report.text and "Stopped by the patient" in report.text


def test_the_page_counts_down_the_bridges_own_rest_between_rho_steps() -> None:
    from backend.services.pages import RHO_REST_S
    from bridge.plan import DEFAULT_REST_S

    assert RHO_REST_S == DEFAULT_REST_S


def test_the_automatic_search_is_planned_for_all_its_steps_and_rests(world: World) -> None:
    from nmes.protocols import DEFAULT_REST_S, RHO_SEARCH_MAX_STEPS, rho_search_plan_s

    clin, sid, rid = world.client("clinician"), world.ids["session"], world.ids["run"]
    clin.post(f"/api/v1/runs/{rid}/stop").raise_for_status()  # the session is free
    plan_s = rho_search_plan_s()
    assert plan_s == RHO_SEARCH_MAX_STEPS * 4.0 + (RHO_SEARCH_MAX_STEPS - 1) * DEFAULT_REST_S + 1
    too_long = clin.post(f"/api/v1/sessions/{sid}/runs",
                         json={"kind": "rho_test", "mode": "auto", "duration_s": plan_s + 1})
    assert too_long.status_code == 422 and "duration_s" in too_long.text
    r = clin.post(f"/api/v1/sessions/{sid}/runs", json={"kind": "rho_test", "mode": "auto"})
    assert r.status_code == 201 and r.json()["duration_s"] == plan_s, r.text
