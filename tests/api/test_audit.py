"""The audit log: every access to patient data recorded; the hash chain detects tampering."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from typing import Any

import pytest
from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from backend.audit import GENESIS_HASH, _content, entry_hash
from backend.models import AuditEntry, AuditHead
from tests.api.world import World

CONTENT = ("id", "at", "actor_kind", "actor_id", "actor_name", "action", "resource",
           "resource_id", "patient_id", "ip", "detail")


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


def _rechain(db: Session, hash_fn: Callable[[str, dict[str, Any]], str],
             from_index: int = 0) -> list[int]:
    """What an attacker with database access does: re-chain every row from ``from_index``
    with ``hash_fn`` and move the head along."""
    ids = list(db.scalars(select(AuditEntry.id).order_by(AuditEntry.id)))
    prev = db.get(AuditEntry, ids[from_index - 1]).hash if from_index else GENESIS_HASH  # type: ignore[union-attr]
    for entry_id in ids[from_index:]:
        row = db.get(AuditEntry, entry_id)
        assert row is not None
        row.prev_hash = prev
        row.hash = prev = hash_fn(prev, _content({c: getattr(row, c) for c in CONTENT}))
    db.execute(update(AuditHead).where(AuditHead.id == 1).values(last_hash=prev))
    db.commit()
    return ids


def _unkeyed(prev: str, content: dict[str, Any]) -> str:
    canonical = json.dumps(content, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256((prev + canonical).encode()).hexdigest()


@pytest.mark.parametrize("hash_fn", [_unkeyed, lambda p, c: entry_hash(b"guessed key", p, c)],
                         ids=["unkeyed-sha256", "wrong-key"])
def test_rewritten_and_rechained_log_is_detected_without_the_key(
        world: World, db: Session, hash_fn: Callable[[str, dict[str, Any]], str]) -> None:
    make_entries(world)
    ids = db.scalars(select(AuditEntry.id).order_by(AuditEntry.id)).all()
    row = db.get(AuditEntry, ids[1])
    assert row is not None
    row.actor_name = "someone else"
    db.commit()
    _rechain(db, hash_fn, from_index=1)
    result = verify(world)
    assert result["ok"] is False and result["first_broken_id"] == ids[1]
    assert "keyed hash" in str(result["reason"])


def test_rechained_with_the_key_still_contradicts_the_checkpoints(world: World,
                                                                  db: Session) -> None:
    """Even a re-chain with the right key (a stolen key) leaves the signed checkpoints of the
    original entries behind, outside the database."""
    make_entries(world)
    key = world.app.state.settings.audit_hmac_key
    ids = db.scalars(select(AuditEntry.id).order_by(AuditEntry.id)).all()
    db.execute(update(AuditEntry).where(AuditEntry.id == ids[1]).values(actor_name="x"))
    db.commit()
    _rechain(db, lambda p, c: entry_hash(key, p, c), from_index=1)
    result = verify(world)
    assert result["ok"] is False and "differs from its checkpoint" in str(result["reason"])


def test_every_row_deleted_and_the_head_reset_is_detected(world: World, db: Session) -> None:
    make_entries(world)
    db.execute(delete(AuditEntry))
    db.execute(update(AuditHead).values(last_id=0, last_hash=GENESIS_HASH))
    db.commit()
    result = verify(world)
    assert result["ok"] is False and "head reset" in str(result["reason"])


def test_last_rows_deleted_and_the_head_moved_back_is_detected(world: World,
                                                               db: Session) -> None:
    make_entries(world)
    rows = db.scalars(select(AuditEntry).order_by(AuditEntry.id)).all()
    keep = rows[1]
    db.execute(delete(AuditEntry).where(AuditEntry.id > keep.id))
    db.execute(update(AuditHead).values(last_id=keep.id, last_hash=keep.hash))
    db.commit()
    result = verify(world)
    assert result["ok"] is False and "head reset" in str(result["reason"])


def test_a_forged_checkpoint_line_is_detected(world: World) -> None:
    make_entries(world)
    anchor = world.app.state.settings.audit_anchor_path
    with anchor.open("a") as f:
        f.write(json.dumps({"at": "2026-01-01T00:00:00+00:00", "last_id": 1,
                            "last_hash": "0" * 64, "sig": "0" * 64}) + "\n")
    result = verify(world)
    assert result["ok"] is False and "wrong signature" in str(result["reason"])


def test_nmes_audit_verify_checks_the_same_chain(world: World, db: Session,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from nmes_cli.main import main

    make_entries(world)
    settings = world.app.state.settings
    env = {"DATABASE_URL": settings.database_url, "SECRET_KEY": settings.secret_key,
           "NMES_AUDIT_ANCHOR": str(settings.audit_anchor_path)}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        assert main(["audit", "verify"]) == 0
        assert "intact" in capsys.readouterr().out
        mp.setenv("SECRET_KEY", "another key")  # the wrong key: nothing verifies
        assert main(["audit", "verify"]) == 1
        mp.setenv("SECRET_KEY", settings.secret_key)
        db.execute(update(AuditEntry).where(AuditEntry.id == 2).values(ip="10.9.9.9"))
        db.commit()
        assert main(["audit", "verify"]) == 1
        out = capsys.readouterr().out
        assert "BROKEN" in out and "entry 2" in out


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
