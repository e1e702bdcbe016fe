"""The audit log: every access to patient data recorded; the hash chain detects tampering."""

from __future__ import annotations

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from backend.models import AuditEntry
from tests.api.conftest import World


def make_entries(world: World) -> None:
    clin, pid = world.client("clinician"), world.ids["patient"]
    for _ in range(3):
        assert clin.get(f"/api/v1/patients/{pid}").status_code == 200
    assert clin.patch(f"/api/v1/patients/{pid}", json={"notes": "left knee"}).status_code == 200


def verify(world: World) -> dict[str, object]:
    r = world.client("admin").get("/api/v1/audit/verify")
    assert r.status_code == 200
    return r.json()  # type: ignore[no-any-return]


def test_reads_and_writes_are_recorded_with_who_and_where(world: World, db: Session) -> None:
    make_entries(world)
    rows = db.scalars(select(AuditEntry).where(AuditEntry.patient_id == world.ids["patient"])
                      .order_by(AuditEntry.id)).all()
    actions = [(r.action, r.resource) for r in rows]
    assert actions.count(("read", "patient")) == 3 and ("update", "patient") in actions
    assert all(r.actor_kind == "user" and r.actor_id == world.ids["clinician"] for r in rows)
    assert all(r.ip == "testclient" for r in rows)
    # a refused access changes no data, but the attempt is logged (who, what, from where)
    n = len(rows)
    other = world.client("other_clinician")
    assert other.get(f"/api/v1/patients/{world.ids['patient']}").status_code == 403
    assert other.patch(f"/api/v1/patients/{world.ids['patient']}",
                       json={"notes": "overwritten"}).status_code == 403
    db.expire_all()
    after = db.scalars(select(AuditEntry).where(AuditEntry.patient_id == world.ids["patient"])
                       .order_by(AuditEntry.id)).all()
    denied = after[n:]
    assert [(r.action, r.resource) for r in denied] == [("denied", "patient")] * 2
    assert all(r.actor_id == world.ids["other_clinician"] and r.ip == "testclient"
               for r in denied)
    assert "belongs to another clinic" not in str(denied[0].detail)  # the target, not the reason
    assert world.client("clinician").get(
        f"/api/v1/patients/{world.ids['patient']}").json()["notes"] == "left knee"
    assert verify(world)["ok"] is True


def test_chain_verifies_when_untouched(world: World) -> None:
    make_entries(world)
    result = verify(world)
    assert result["ok"] is True and result["n_entries"] >= 4  # type: ignore[operator]


def test_altered_row_is_detected(world: World, db: Session) -> None:
    make_entries(world)
    target = db.scalars(select(AuditEntry.id).order_by(AuditEntry.id)).all()[2]
    db.execute(update(AuditEntry).where(AuditEntry.id == target).values(action="delete"))
    db.commit()
    result = verify(world)
    assert result["ok"] is False and result["first_broken_id"] == target
    assert "altered" in str(result["reason"])


def test_altered_row_with_recomputed_hash_breaks_the_next_link(world: World,
                                                                db: Session) -> None:
    from backend.audit import _content, entry_hash

    make_entries(world)
    ids = db.scalars(select(AuditEntry.id).order_by(AuditEntry.id)).all()
    row = db.get(AuditEntry, ids[1])
    assert row is not None
    row.actor_name = "someone else"
    content = _content({c: getattr(row, c) for c in ("id", "at", "actor_kind", "actor_id",
                                                    "actor_name", "action", "resource",
                                                    "resource_id", "patient_id", "ip",
                                                    "detail")})
    row.hash = entry_hash(row.prev_hash, content)
    db.commit()
    result = verify(world)
    assert result["ok"] is False and result["first_broken_id"] == ids[2]


def test_deleted_rows_are_detected(world: World, db: Session) -> None:
    make_entries(world)
    ids = db.scalars(select(AuditEntry.id).order_by(AuditEntry.id)).all()
    db.execute(delete(AuditEntry).where(AuditEntry.id == ids[1]))
    db.commit()
    result = verify(world)
    assert result["ok"] is False and result["first_broken_id"] == ids[2]
    assert "missing" in str(result["reason"])


def test_deleted_last_row_is_detected(world: World, db: Session) -> None:
    make_entries(world)
    last = db.scalars(select(AuditEntry.id).order_by(AuditEntry.id.desc())).first()
    db.execute(delete(AuditEntry).where(AuditEntry.id == last))
    db.commit()
    result = verify(world)
    assert result["ok"] is False and "removed at the end" in str(result["reason"])


def test_concurrent_writers_keep_one_chain(world: World) -> None:
    import threading

    pid = world.ids["patient"]
    errors: list[str] = []

    def reader(name: str) -> None:
        client = world.client(name)
        for _ in range(8):
            r = client.get(f"/api/v1/patients/{pid}")
            if r.status_code != 200:
                errors.append(r.text)

    threads = [threading.Thread(target=reader, args=(n,)) for n in ("clinician", "admin") * 2]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    assert errors == []
    result = verify(world)
    assert result["ok"] is True and result["n_entries"] == 32
