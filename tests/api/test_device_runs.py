"""Device API: claim, start, chunks (idempotent, validated), finish, stop, metrics."""

from __future__ import annotations

import json
import threading
from typing import Any

import numpy as np
import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.models import AuditEntry, Run, RunChunk
from backend.routers import device as device_router
from backend.services import runs as runs_service
from tests.api.world import World, chunk_body, claim_and_start


def stored_chunks(db: Session, run_id: int) -> int:
    db.expire_all()
    return int(db.scalar(select(func.count()).select_from(RunChunk)
                         .where(RunChunk.run_id == run_id)) or 0)


def test_claim_gives_the_confirmed_run_once_then_204(world: World) -> None:
    plan = claim_and_start(world)
    assert plan["kind"] == "rho_test" and plan["mode"] == "single" and plan["pw_us"] == 150.0
    assert plan["pw_upper_us"] == 300.0 and plan["current_ma"] == 80.0
    assert world.client("device").get("/api/v1/device/runs/next").status_code == 204
    assert world.client("other_device").get("/api/v1/device/runs/next").status_code == 204


def test_long_poll_claims_a_run_confirmed_while_waiting(world: World, db: Session,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    dev, clin = world.client("device"), world.client("clinician")
    rid = world.ids["run"]
    assert clin.post(f"/api/v1/runs/{rid}/stop").json()["status"] == "cancelled"
    sid = world.ids["session"]
    r = clin.post(f"/api/v1/sessions/{sid}/runs",
                  json={"kind": "rho_test", "mode": "single", "pw_us": 120})
    new_id = r.json()["id"]
    result: dict[str, Any] = {}
    waiting = threading.Event()
    claim = device_router._claim

    def observed_claim(*args: Any) -> Any:
        plan = claim(*args)
        if plan is None:
            waiting.set()  # the poll found nothing and waits: now confirm
        return plan

    monkeypatch.setattr(device_router, "_claim", observed_claim)

    def poll() -> None:
        result["r"] = dev.get("/api/v1/device/runs/next",
                              params={"wait_s": device_router.MAX_WAIT_S})

    th = threading.Thread(target=poll)
    th.start()
    assert waiting.wait(10), "the long poll never started waiting"
    assert clin.post(f"/api/v1/runs/{new_id}/confirm").status_code == 200
    # the poll waits up to MAX_WAIT_S (30 s): back within 10 only if the confirmation woke it
    th.join(10)
    assert not th.is_alive(), "the long poll did not wake when the run was confirmed"
    assert result["r"].status_code == 200 and result["r"].json()["run_id"] == new_id


def test_chunks_finish_and_metrics(world: World, db: Session) -> None:
    plan = claim_and_start(world)
    rid, dev = plan["run_id"], world.client("device")
    for seq in range(3):
        r = dev.put(f"/api/v1/device/runs/{rid}/chunks/{seq}", json=chunk_body(seq * 1.0, 200))
        assert r.status_code == 201, r.text
    finish = {"status": "completed", "n_chunks": 4, "n_samples": 800,
              "timing": {"tick_p50_ms": 0.1, "tick_p99_ms": 0.5, "jitter_ms": 0.05,
                         "missed_deadlines": 0},
              "rho_result": {"rho_min_us": 120, "rho_max_us": 250, "steps": [
                  {"pw_us": 150, "angle_deg": 18.0}], "advise_raise_current": False}}
    r = dev.post(f"/api/v1/device/runs/{rid}/finish", json=finish)
    assert r.status_code == 200 and r.json()["status"] == "ending"
    assert r.json()["missing_chunks"] == [3]
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/3", json=chunk_body(3.0, 200))
    assert r.status_code == 201
    run = world.client("clinician").get(f"/api/v1/runs/{rid}").json()
    assert run["status"] == "completed" and run["n_samples"] == 800
    assert run["metrics"]["n_samples"] == 800
    assert run["rho_result"]["rho_max_us"] == 250
    # identical finish again: 200; a different one: 409
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json=finish).status_code == 200
    changed = {**finish, "n_samples": 801}
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json=changed).status_code == 409
    # read back exactly: float64 time, float32 samples
    s = world.client("clinician").get(f"/api/v1/runs/{rid}/samples").json()
    assert s["n_samples"] == 800 and s["columns"]["t_s"][200] == 1.0
    sent = chunk_body(0.0, 200)
    assert s["columns"]["t_s"][:200] == sent["t_s"]
    assert s["columns"]["angle_deg"][:200] == [float(np.float32(v)) for v in sent["angle_deg"]]
    d = world.client("clinician").get(f"/api/v1/runs/{rid}/samples",
                                      params={"max_points": 100}).json()
    assert d["n_points"] <= 100 and d["columns"]["t_s"][-1] == s["columns"]["t_s"][-1]


def test_chunk_upload_is_idempotent_and_conflicts_on_different_content(
        world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    body = chunk_body(0.0, 100)
    first = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=body)
    again = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=body)
    assert (first.status_code, again.status_code) == (201, 200)
    assert again.json()["stored"] is False
    other = chunk_body(0.0, 100, pw_us=151.0)
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=other)
    assert r.status_code == 409 and "different content" in r.json()["detail"]
    assert stored_chunks(db, rid) == 1
    assert db.get(Run, rid).n_samples == 100  # type: ignore[union-attr]


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda b: b["angle_deg"].__setitem__(3, float("nan")), "finite"),
    (lambda b: b["ref_deg"].__setitem__(0, float("inf")), "finite"),
    (lambda b: b["t_s"].__setitem__(5, b["t_s"][4]), "increase"),
    (lambda b: b["pw_us"].__setitem__(7, 301.0), "bounds"),
    (lambda b: b["pw_us"].__setitem__(7, -1.0), "bounds"),
    (lambda b: b["angle_deg"].pop(), "values"),
    (lambda b: b.pop("pw_us"), "pw_us"),
    (lambda b: b.__setitem__("extra", {"Bad Name": [0.0] * 50}), "extra column"),
    (lambda b: b.update(chunk_body(0.0, 4001)), "4000"),
    (lambda b: b["angle_deg"].__setitem__(4, 1e39), "angle_deg[4]=1e+39 is beyond float32"),
    (lambda b: b["pw_us"].__setitem__(2, "150"), "pw_us.2"),
    (lambda b: b["ref_deg"].__setitem__(6, True), "ref_deg.6"),
    (lambda b: b["extra"].__setitem__("u_us", ["1"] * 50), "extra.u_us.0"),
])
def test_invalid_chunks_are_rejected_whole(world: World, db: Session, mutate: Any,
                                           message: str) -> None:
    rid = claim_and_start(world)["run_id"]
    body = chunk_body(0.0, 50, u_us=[0.0] * 50)
    mutate(body)
    # json.dumps writes NaN/Infinity tokens, as a careless client would
    r = world.client("device").put(f"/api/v1/device/runs/{rid}/chunks/0",
                                   content=json.dumps(body),
                                   headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert message in r.text
    assert stored_chunks(db, rid) == 0


@pytest.mark.parametrize("column", ["t_s", "ref_deg", "angle_deg", "pw_us", "u_us"])
def test_samples_are_json_numbers_only_each_refusal_names_column_and_index(
        world: World, db: Session, column: str) -> None:
    # the samples' type check is pydantic's strict float (no Python validator per sample): a
    # string, a boolean, null or a nested value at any index of any column is refused, never
    # converted, and the 422 names the column and the index, as docs/device-api.md says
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    where = f"extra.{column}.7" if column == "u_us" else f"{column}.7"
    for bad in ("1", True, False, None, [1.0], {"v": 1.0}):
        body = chunk_body(0.0, 20, u_us=[0.0] * 20)
        (body["extra"] if column == "u_us" else body)[column][7] = bad
        r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=body)
        assert r.status_code == 422, (bad, r.text)
        assert where in r.text and "valid number" in r.text, (bad, r.text)
    assert stored_chunks(db, rid) == 0
    ok = chunk_body(0.0, 20, u_us=[0.0] * 20)
    if column == "t_s":
        ok["t_s"][0] = 0  # integers are numbers too
    else:
        (ok["extra"] if column == "u_us" else ok)[column][7] = 1
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=ok).status_code == 201


def test_non_finite_and_beyond_float32_samples_are_refused_in_extra_columns(
        world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    for bad, message in ((float("nan"), "extra.u_us.7"), (float("inf"), "extra.u_us.7"),
                         (1e39, "u_us[7]=1e+39 is beyond float32"),
                         (-3.5e38, "u_us[7]=-3.5e+38 is beyond float32")):
        body = chunk_body(0.0, 20, u_us=[0.0] * 20)
        body["extra"]["u_us"][7] = bad
        r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", content=json.dumps(body),
                    headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and message in r.text, (bad, r.text)
    assert stored_chunks(db, rid) == 0
    body = chunk_body(0.0, 20, u_us=[0.0] * 20)
    body["extra"]["u_us"][7] = 3.4e38  # within float32's range: stored
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=body).status_code == 201


def test_chunk_time_must_follow_the_neighbours(world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/1", json=chunk_body(1.0, 10)).status_code \
        == 201
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/2", json=chunk_body(0.5, 10))
    assert r.status_code == 422 and "not after the end of chunk 1" in r.json()["detail"]
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.99, 10))
    assert r.status_code == 422 and "not before the start of chunk 1" in r.json()["detail"]
    assert stored_chunks(db, rid) == 1


def test_chunk_time_is_checked_against_every_stored_chunk(world: World, db: Session) -> None:
    """Chunk 2 may not fall inside chunk 0's time while chunk 1 is absent (chunk 1 could never
    be stored afterwards)."""
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.0, 100)).status_code \
        == 201
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/2", json=chunk_body(0.25, 10))
    assert r.status_code == 422 and "not after the end of chunk 0" in r.json()["detail"]
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/5", json=chunk_body(2.0, 10)).status_code \
        == 201
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/3", json=chunk_body(2.01, 10))
    assert r.status_code == 422 and "not before the start of chunk 5" in r.json()["detail"]
    for seq, t0 in ((1, 0.5), (2, 1.0), (3, 1.5)):
        r = dev.put(f"/api/v1/device/runs/{rid}/chunks/{seq}", json=chunk_body(t0, 10))
        assert r.status_code == 201, r.text
    assert stored_chunks(db, rid) == 5


def test_chunk_numbers_and_n_chunks_share_one_limit(world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/100000", json=chunk_body(0.0, 10))
    assert r.status_code == 422 and "seq" in r.json()["detail"]
    fin = {"status": "completed", "n_chunks": 100_001, "n_samples": 10}
    r = dev.post(f"/api/v1/device/runs/{rid}/finish", json=fin)
    assert r.status_code == 422 and "n_chunks" in r.json()["detail"]
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/99999",
                   json=chunk_body(0.0, 10)).status_code == 201
    fin = {"status": "completed", "n_chunks": 100_000, "n_samples": 10}
    r = dev.post(f"/api/v1/device/runs/{rid}/finish", json=fin)
    assert r.status_code == 200 and r.json()["status"] == "ending"


def test_a_chunk_beyond_the_reported_count_is_refused(world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    for seq in (0, 1):
        dev.put(f"/api/v1/device/runs/{rid}/chunks/{seq}", json=chunk_body(seq * 0.5, 10))
    fin = {"status": "completed", "n_chunks": 3, "n_samples": 30}
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json=fin).json()["missing_chunks"] \
        == [2]
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/3", json=chunk_body(2.0, 10))
    assert r.status_code == 409 and "chunk 3 is beyond" in r.json()["detail"]
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/2", json=chunk_body(1.0, 10))
    assert r.status_code == 201
    assert world.client("clinician").get(f"/api/v1/runs/{rid}").json()["status"] == "completed"


def test_a_finish_that_omits_a_stored_chunk_is_refused(world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    for seq in (0, 5):
        dev.put(f"/api/v1/device/runs/{rid}/chunks/{seq}", json=chunk_body(seq * 0.5, 10))
    fin = {"status": "completed", "n_chunks": 3, "n_samples": 30}
    r = dev.post(f"/api/v1/device/runs/{rid}/finish", json=fin)
    assert r.status_code == 409 and "chunk 5" in r.json()["detail"]
    assert db.get(Run, rid).finish_report is None  # type: ignore[union-attr]


def test_malformed_and_oversize_bodies(world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", content=b'{"t_s": [0.0,',
                headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and "JSON" in r.text
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", content=b"NaN" * 10,
                headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    huge = b'{"t_s": [' + b"0.0," * 700_000 + b"0.0]}"
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", content=huge,
                headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and "larger than" in r.json()["detail"]
    assert stored_chunks(db, rid) == 0


def test_chunks_refused_before_claim_and_after_finish(world: World) -> None:
    rid, dev = world.ids["run"], world.client("device")
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.0, 10))
    assert r.status_code == 409 and "confirmed" in r.json()["detail"]
    claim_and_start(world)
    dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.0, 10))
    fin = {"status": "stopped", "stop_cause": "patient_button", "stop_t_s": 0.05,
           "n_chunks": 1, "n_samples": 10}
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json=fin).json()["status"] == "stopped"
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/1", json=chunk_body(1.0, 10))
    assert r.status_code == 409
    # a blind retry of a stored chunk and of "started" are still acknowledged
    r = dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.0, 10))
    assert r.status_code == 200 and r.json()["stored"] is False
    assert dev.post(f"/api/v1/device/runs/{rid}/started", json={}).status_code == 200


def test_stopped_finish_needs_a_cause(world: World) -> None:
    rid = claim_and_start(world)["run_id"]
    r = world.client("device").post(f"/api/v1/device/runs/{rid}/finish",
                                    json={"status": "stopped", "n_chunks": 0, "n_samples": 0})
    assert r.status_code == 422 and "stop_cause" in r.json()["detail"]


def test_browser_stop_reaches_the_long_poll_quickly(world: World,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    idle = dev.get(f"/api/v1/device/runs/{rid}/commands", params={"wait_s": 0})
    assert idle.json() == {"stop": False, "cause": None, "requested_at": None}
    result: dict[str, Any] = {}
    waiting = threading.Event()
    read = runs_service.stop_commands

    def observed_read(*args: Any, **kwargs: Any) -> Any:
        answer = read(*args, **kwargs)
        if rid in answer and not answer[rid]["stop"]:
            waiting.set()  # the poll saw no stop and waits: now stop
        return answer

    monkeypatch.setattr(runs_service, "stop_commands", observed_read)

    def poll() -> None:
        result["r"] = dev.get(f"/api/v1/device/runs/{rid}/commands",
                              params={"wait_s": device_router.MAX_WAIT_S})

    th = threading.Thread(target=poll)
    th.start()
    assert waiting.wait(10), "the commands long poll never started waiting"
    assert world.client("clinician").post(f"/api/v1/runs/{rid}/stop").status_code == 200
    # the poll waits up to MAX_WAIT_S (30 s): it is back within 10 only if the stop woke it
    th.join(10)
    assert not th.is_alive(), "the commands long poll did not wake on the stop"
    assert result["r"].json()["stop"] is True and result["r"].json()["cause"] == "browser_stop"


def test_device_cannot_touch_another_devices_run(world: World) -> None:
    rid = world.ids["run"]
    r = world.client("other_device").get(f"/api/v1/device/runs/{rid}")
    assert r.status_code == 403 and "not planned for this device" in r.json()["detail"]


def test_revoked_token_is_refused(world: World) -> None:
    admin = world.client("admin")
    assert admin.post(f"/api/v1/devices/{world.ids['device']}/revoke").status_code == 200
    r = world.client("device").post("/api/v1/device/heartbeat", json={})
    assert r.status_code == 401 and "revoked" in r.json()["detail"]


def test_a_run_without_device_belongs_to_no_device(world: World, db: Session) -> None:
    imported = Run(patient_id=world.ids["patient"], kind="imported", role="tuned",
                   pw_upper_us=300, duration_s=10, ts_s=0.005, status="completed")
    db.add(imported)
    db.commit()
    for who in ("device", "other_device"):
        r = world.client(who).get(f"/api/v1/device/runs/{imported.id}")
        assert r.status_code == 403, (who, r.text)
        r = world.client(who).put(f"/api/v1/device/runs/{imported.id}/chunks/0",
                                  json=chunk_body(0.0, 5))
        assert r.status_code == 403


def test_a_stall_account_reaches_the_clinician(world: World) -> None:
    rid = claim_and_start(world)["run_id"]
    dev, clin = world.client("device"), world.client("clinician")
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/0",
                   json=chunk_body(0.0, 200)).status_code == 201
    stall = {"held_ms": 155.0, "limit_ms": 100.0, "wake_late_ms": 0.0, "sink_ms": 0.01,
             "hook_ms": 0.0, "bookkeeping_ms": 0.01, "sleep_ms": 4.98, "wake_up_ms": 0.0,
             "reference_ms": 0.0, "read_ms": 150.0, "reading_age_ms": 0.0, "phase": "read",
             "window_ms": 410.0, "steal_ms": 0.0, "run_queue_wait_ms": 0.2, "cpu_ms": 3.1,
             "major_faults": 0, "involuntary_switches": 1}
    finish = {"status": "stopped", "stop_cause": "deadline_missed", "stop_t_s": 1.0,
              "n_chunks": 1, "n_samples": 200,
              "timing": {"tick_p50_ms": 0.1, "tick_p99_ms": 0.5, "jitter_ms": 0.05,
                         "missed_deadlines": 0, "stall": stall}}
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json=finish).status_code == 200
    run = clin.get(f"/api/v1/runs/{rid}").json()
    assert run["timing"]["stall"] == stall
    detail = run["stop_detail"]
    assert "held 155 ms (limit 100 ms)" in detail and "reading the goniometer (150.0 ms)" in detail
    assert "woke 0.0 ms after its deadline" in detail
    assert "hypervisor held back 0 ms" in detail and "0 page faults" in detail
    # an account that names no known phase is refused
    bad = {**finish, "timing": {**finish["timing"], "stall": {**stall, "phase": "elsewhere"}}}
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json=bad).status_code == 422


def test_stop_words_of_a_stall() -> None:
    from backend.services.run_text import stall_text, stop_text

    stall = {"held_ms": 180.4, "limit_ms": 100.0, "wake_late_ms": 176.0, "sink_ms": 0.02,
             "hook_ms": 0.0, "bookkeeping_ms": 0.01, "sleep_ms": 4.3, "wake_up_ms": 176.0,
             "reference_ms": 0.01, "read_ms": 0.05, "reading_age_ms": 0.0, "phase": "wake_up"}
    words = stop_text("deadline_missed", {"stall": stall})
    assert words is not None and words["detail"] == stall_text({"stall": stall})
    assert words["detail"].startswith("The PW was held 180 ms (limit 100 ms), most of it in "
                                      "waking up for the next tick")
    assert "previous tick's work after its PW took 0.0 ms" in words["detail"]
    assert "Meanwhile" not in words["detail"]  # a bridge that did not sample the kernel
    assert "detail" not in (stop_text("deadline_missed", {"tick_p99_ms": 0.3}) or {})
    assert "detail" not in (stop_text("angle_missing", {"stall": stall}) or {})
    assert stall_text({"stall": {"phase": "read"}}) is None  # an incomplete account: no words


def test_a_stall_of_the_whole_machine_is_named_as_the_hosts() -> None:
    from backend.services.run_text import host_froze, stall_text

    stall = {"held_ms": 130.0, "limit_ms": 100.0, "wake_late_ms": 125.0, "sink_ms": 0.02,
             "hook_ms": 0.0, "bookkeeping_ms": 0.01, "sleep_ms": 4.8, "wake_up_ms": 125.0,
             "reference_ms": 0.01, "read_ms": 0.05, "reading_age_ms": 0.0, "phase": "wake_up",
             "window_ms": 520.0, "steal_ms": 250.0, "run_queue_wait_ms": 0.1, "cpu_ms": 9.0,
             "major_faults": 0, "involuntary_switches": 0}
    assert host_froze(stall)
    assert "its host stopped for that long" in (stall_text({"stall": stall}) or "")
    calm = {**stall, "steal_ms": 10.0}  # the same stall on a machine its host let run
    assert not host_froze(calm) and not host_froze({**stall, "steal_ms": None})
    assert "host stopped" not in (stall_text({"stall": calm}) or "")


def test_uploads_are_audited_once_per_run_stream_and_when_the_run_completes(
        world: World, db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    for seq in range(4):
        assert dev.put(f"/api/v1/device/runs/{rid}/chunks/{seq}",
                       json=chunk_body(seq * 0.5, 100)).status_code == 201
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/3",  # a retry: no entry
                   json=chunk_body(1.5, 100)).status_code == 200

    def sample_entries() -> list[dict[str, Any]]:
        db.expire_all()
        return [e.detail for e in db.scalars(select(AuditEntry).where(
            AuditEntry.resource == "samples", AuditEntry.resource_id == str(rid),
            AuditEntry.action == "create").order_by(AuditEntry.id))]

    # the stream's first chunk only, not one entry per chunk (two a second per chair)
    assert sample_entries() == [{"seq": 0, "n": 100, "n_chunks": 1}]
    fin = {"status": "completed", "n_chunks": 6, "n_samples": 600}
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json=fin).json()["status"] == "ending"
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/4",
                   json=chunk_body(2.0, 100)).status_code == 201
    assert dev.put(f"/api/v1/device/runs/{rid}/chunks/5",
                   json=chunk_body(2.5, 100)).status_code == 201
    # a chunk that arrives while the run is ending is still the device's stream; the one that
    # completes the run closes it and is audited
    assert [e["seq"] for e in sample_entries()] == [0, 5]
    assert db.get(Run, rid).status == "completed"  # type: ignore[union-attr]


def test_every_stop_cause_of_the_bridge_is_accepted_and_explained_to_the_clinician():
    from typing import get_args

    from backend.schemas import StopCause as BackendCause
    from backend.services.run_text import STOP_CAUSES, stop_text
    from bridge.safety import StopCause

    for cause in StopCause:
        assert cause.value in get_args(BackendCause), cause
        what, _ = STOP_CAUSES[cause.value]
        assert (stop_text(cause.value, None) or {}).get("what") == what


def test_a_device_cause_and_the_delivered_frequency_are_stored(world: World,
                                                              db: Session) -> None:
    rid = claim_and_start(world)["run_id"]
    dev = world.client("device")
    dev.put(f"/api/v1/device/runs/{rid}/chunks/0", json=chunk_body(0.0, 10))
    fin = {"status": "stopped", "stop_cause": "electrode_error", "stop_t_s": 0.05,
           "n_chunks": 1, "n_samples": 10, "delivered_frequency_hz": 32.787}
    assert dev.post(f"/api/v1/device/runs/{rid}/finish", json=fin).status_code == 200
    db.expire_all()
    run = db.get(Run, rid)
    assert run is not None and run.stop_cause == "electrode_error"
    assert run.finish_report["delivered_frequency_hz"] == 32.787
    bad = {**fin, "delivered_frequency_hz": -1.0}  # named in the 422, nothing changes
    r = dev.post(f"/api/v1/device/runs/{rid}/finish", json=bad)
    assert r.status_code == 422 and "delivered_frequency_hz" in r.text
