"""Imports are validated like a device's chunks: line-numbered 422s, never a 500, nothing
stored; an admin voids a run (kept, audited, out of training and the tables)."""

from __future__ import annotations

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.models import AuditEntry, Run, TherapySession
from backend.services.history import history_tables
from tests.api.world import World

HEADER = "t_s,ref_deg,angle_deg,pw_us"


def csv_text(n: int = 500, ts_s: float = 0.01, *, end: str = "\n",
             change: dict[int, str] | None = None) -> str:
    """A plausible recording of ``n`` samples; ``change`` replaces sample k's line."""
    rows = [f"{k * ts_s:.4f},10.0,{5 + 0.001 * k:.3f},150" for k in range(n)]
    for k, line in (change or {}).items():
        rows[k] = line
    return end.join([HEADER, *rows]) + end


def post(world: World, text: str, role: str = "tuned") -> tuple[int, str]:
    r = world.client("clinician").post(f"/api/v1/patients/{world.ids['patient']}/import",
                                       json={"csv": text, "name": "past.csv", "role": role})
    return r.status_code, r.json().get("detail", "") if r.status_code != 201 else ""


def table_run_ids(db: Session, patient_id: int) -> set[int]:
    """The runs the history tables count."""
    db.expire_all()
    session_list = list(db.scalars(select(TherapySession)
                                   .where(TherapySession.patient_id == patient_id)))
    run_list = list(db.scalars(select(Run).where(Run.patient_id == patient_id)))
    tables = history_tables(session_list, run_list, [])
    return {c["run_id"] for row in tables["rows"] for c in row["cells"].values()
            if c["run_id"] is not None}


def n_runs(db: Session) -> int:
    db.expire_all()
    return int(db.scalar(select(func.count()).select_from(Run).where(Run.kind == "imported"))
               or 0)


@pytest.mark.parametrize(("text", "message"), [
    (csv_text(2), "line 3: 2 samples; an import needs at least 50"),
    (csv_text(60, ts_s=0.01), "lasts 0.59 s"),
    (csv_text(change={499: "1e300,10,5,150"}), "line 501: t_s=1e+300 s is beyond"),
    (csv_text(500, ts_s=0.5), "sample step 500 ms (median) is outside the protocols' 4.5-22 ms"),
    (csv_text(3000, ts_s=0.001), "sample step 1 ms"),
    (csv_text(change={499: "30.0,10,5,150"}), "line 501: a gap of 25.02 s"),
    (csv_text(change={10: "0.1000,10,400.5,150"}), "line 12: angle_deg=400.5"),
    (csv_text(change={0: "-1,10,5,150"}), "line 2: t_s=-1 is negative"),
    (csv_text(end="\r", change={3: "0.03,10,x,150"}), "line 5: column angle_deg: 'x'"),
    (HEADER + "\n0,1,2,3\n\"0.01,1,2,3\n", "line 3"),
])
def test_bad_imports_get_a_line_numbered_422_and_store_nothing(
        world: World, db: Session, text: str, message: str) -> None:
    status, detail = post(world, text)
    assert status == 422 and message in detail, detail
    assert n_runs(db) == 0


@pytest.mark.parametrize("end", ["\n", "\r\n", "\r"])
def test_any_line_end_imports(world: World, db: Session, end: str) -> None:
    assert post(world, csv_text(end=end))[0] == 201
    assert n_runs(db) == 1


def test_an_admin_voids_a_run_kept_audited_and_out_of_training_and_tables(
        world: World, db: Session) -> None:
    pid = world.ids["patient"]
    clinician, admin = world.client("clinician"), world.client("admin")
    r = clinician.post(f"/api/v1/patients/{pid}/import",
                       json={"csv": csv_text(), "name": "bad day.csv", "role": "tuned",
                             "session_id": world.ids["session"]})
    run_id = r.json()["id"]
    assert [t["id"] for t in clinician.get(f"/api/v1/patients/{pid}/training-runs").json()] \
        == [run_id]
    assert table_run_ids(db, pid) == {run_id}
    r = clinician.post(f"/api/v1/runs/{run_id}/void", json={"reason": "electrode fell off"})
    assert r.status_code == 403  # admins only
    r = admin.post(f"/api/v1/runs/{run_id}/void", json={"reason": ""})
    assert r.status_code == 422
    r = admin.post(f"/api/v1/runs/{run_id}/void", json={"reason": "electrode fell off"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["voided_at"] and body["void_reason"] == "electrode fell off"
    assert admin.post(f"/api/v1/runs/{run_id}/void",
                      json={"reason": "again"}).status_code == 409
    assert clinician.get(f"/api/v1/patients/{pid}/training-runs").json() == []
    assert table_run_ids(db, pid) == set()
    assert clinician.get(f"/api/v1/runs/{run_id}").status_code == 200  # kept
    assert clinician.get(f"/api/v1/runs/{run_id}/samples").json()["n_samples"] == 500
    db.expire_all()
    entry = db.scalars(select(AuditEntry).where(AuditEntry.action == "void")).one()
    assert entry.resource_id == str(run_id) and entry.patient_id == pid
    assert entry.actor_id == world.ids["admin"] and entry.detail["reason"] == "electrode fell off"


def test_a_run_that_is_not_finished_cannot_be_voided(world: World) -> None:
    r = world.client("admin").post(f"/api/v1/runs/{world.ids['run']}/void",
                                   json={"reason": "wrong patient"})
    assert r.status_code == 409 and "finished" in r.json()["detail"]
