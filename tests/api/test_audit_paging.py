"""The audit log read by an admin: filters, keyset pages, and 422 for bad filter values."""

from __future__ import annotations

import datetime as dt
import re
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.models import AuditEntry
from backend.services.audit_log import ACTIONS
from tests.api.world import World
from tests.support import REPO_ROOT


def make_entries(world: World, n: int = 12) -> None:
    clin, pid = world.client("clinician"), world.ids["patient"]
    for _ in range(n):
        assert clin.get(f"/api/v1/patients/{pid}").status_code == 200
    assert clin.patch(f"/api/v1/patients/{pid}", json={"notes": "left knee"}).status_code == 200


def all_pages(admin: Any, **params: Any) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    cursor: str | None = None
    while True:
        r = admin.get("/api/v1/audit", params={**params, **({"before_id": cursor} if cursor
                                                            else {})})
        assert r.status_code == 200, r.text
        out.extend(r.json())
        cursor = r.headers.get("x-audit-older-before-id")
        if cursor is None:
            return out


def test_pages_cover_the_log_once_newest_first(world: World, db: Session) -> None:
    make_entries(world)
    admin = world.client("admin")
    total = db.scalar(select(func.count()).select_from(AuditEntry))
    seen = all_pages(admin, limit=5)
    ids = [e["id"] for e in seen]
    assert len(ids) == total and ids == sorted(ids, reverse=True)  # no gap, no repeat
    first = admin.get("/api/v1/audit", params={"limit": 5})
    assert "x-audit-newer-after-id" not in first.headers  # the newest page
    second = admin.get("/api/v1/audit", params={"limit": 5, "before_id": ids[4]})
    assert [e["id"] for e in second.json()] == ids[5:10]
    back = admin.get("/api/v1/audit", params={"limit": 5,
                                              "after_id": second.headers["x-audit-newer-after-id"]})
    assert [e["id"] for e in back.json()] == ids[:5]  # newer page = the first one again


def test_filters_select_what_they_say(world: World) -> None:
    make_entries(world)
    admin, pid = world.client("admin"), world.ids["patient"]
    mine = all_pages(admin, actor="LIN_A", limit=4)  # part of the name, any case, _ literal
    assert mine and all(e["actor_name"] == "clin_a" for e in mine)
    updates = all_pages(admin, action="update", patient_id=pid)
    assert updates and all(e["action"] == "update" and e["patient_id"] == pid for e in updates)
    reads = all_pages(admin, action="read", resource="patient", patient_id=pid)
    assert len(reads) >= 12
    today = dt.datetime.now(dt.UTC).date()
    assert len(all_pages(admin, since=today.isoformat(), until=today.isoformat())) >= 13
    assert all_pages(admin, until=(today - dt.timedelta(days=1)).isoformat()) == []
    assert all_pages(admin, since=(today + dt.timedelta(days=1)).isoformat()) == []
    assert all_pages(admin, actor="100%_nobody") == []  # LIKE wildcards are taken literally


def test_bad_filter_values_get_422_naming_them_and_change_nothing(world: World,
                                                                 db: Session) -> None:
    make_entries(world, 2)
    admin = world.client("admin")
    count = db.scalar(select(func.count()).select_from(AuditEntry))
    bad = {
        "action": ({"action": "DROP TABLE"}, "query.action"),
        "resource": ({"resource": "x" * 41}, "query.resource"),
        "since": ({"since": "2026-13-01"}, "query.since"),
        "until": ({"until": "yesterday"}, "query.until"),
        "patient": ({"patient_id": "-3"}, "query.patient_id"),
        "limit": ({"limit": "0"}, "query.limit"),
        "limit_max": ({"limit": "501"}, "query.limit"),
        "actor": ({"actor": "a" * 201}, "query.actor"),
        "cursor": ({"before_id": "abc"}, "query.before_id"),
    }
    for what, (params, name) in bad.items():
        r = admin.get("/api/v1/audit", params=params)
        assert r.status_code == 422 and name in r.text, (what, r.text)
        page = admin.get("/admin/audit", params=params)
        assert page.status_code == 422 and name in page.text, what
        assert "text/html" in page.headers["content-type"]
    empty = admin.get("/api/v1/audit", params={"since": "2026-05-02", "until": "2026-05-01"})
    assert empty.status_code == 422 and "the date range is empty" in empty.text
    both = admin.get("/admin/audit", params={"before_id": 5, "after_id": 2})
    assert both.status_code == 422 and "not both" in both.text
    db.expire_all()
    assert db.scalar(select(func.count()).select_from(AuditEntry)) == count
    assert world.client("clinician").get("/api/v1/audit",
                                         params={"action": "DROP TABLE"}).status_code == 403


def test_the_audit_page_pages_and_keeps_its_filter(world: World) -> None:
    make_entries(world)
    admin, pid = world.client("admin"), world.ids["patient"]
    page = admin.get("/admin/audit", params={"limit": 5, "patient_id": pid, "action": "read"})
    assert page.status_code == 200
    assert page.text.count("<tr><td>") == 5  # patient reads are not polling: never folded
    older = re.search(r'href="([^"]+)" class="older"', page.text)
    assert older and f"patient_id={pid}" in older.group(1) and "action=read" in older.group(1)
    nxt = admin.get(older.group(1).replace("&amp;", "&"))
    assert nxt.status_code == 200 and 'class="newer"' in nxt.text and 'class="newest"' in nxt.text


def test_polling_reads_fold_into_one_row_and_details_read_as_words(world: World,
                                                                   db: Session) -> None:
    from backend.models import Job
    from backend.services.audit_log import fold_repeated_reads

    clin, pid = world.client("clinician"), world.ids["patient"]
    job = Job(kind="train_model", patient_id=pid, state="running", params={})
    db.add(job)
    db.commit()
    for _ in range(7):  # a page following the job polls it
        assert clin.get(f"/api/v1/jobs/{job.id}").status_code == 200
    assert clin.patch(f"/api/v1/patients/{pid}", json={"notes": "left knee"}).status_code == 200
    assert clin.get(f"/api/v1/jobs/{job.id}").status_code == 200
    for _ in range(2):  # reads of a patient are not polling: each stays a row
        assert clin.get(f"/api/v1/patients/{pid}").status_code == 200
    entries = list(db.scalars(select(AuditEntry).where(AuditEntry.patient_id == pid)
                              .order_by(AuditEntry.id.desc()).limit(11)))
    rows = fold_repeated_reads(entries)
    assert [(r["entry"].resource, r["entry"].action, r["count"]) for r in rows] == [
        ("patient", "read", 1), ("patient", "read", 1), ("job", "read", 1),
        ("patient", "update", 1), ("job", "read", 7)]
    assert rows[4]["ids"] == [e.id for e in entries[4:]]
    assert rows[4]["first_at"] == entries[-1].at
    update = rows[3]["detail"]
    assert update and all(isinstance(k, str) and isinstance(v, str) for k, v in update)
    page = world.client("admin").get("/admin/audit", params={"patient_id": pid, "limit": 11})
    assert "× 7</span>" in page.text and "<code>{" not in page.text


def test_the_filter_suggests_every_audited_action() -> None:
    literal = re.compile(r'(?:action=|audit_(?:event|access)\(db, \w+, )"([a-z_]+)"'
                         r'(?: if [^"]* else "([a-z_]+)")?')
    found: set[str] = set()
    for path in Path(REPO_ROOT, "backend").rglob("*.py"):
        for first, other in literal.findall(path.read_text()):
            found |= {first, other} - {""}
    assert {"read", "denied", "login_failed", "deactivate"} <= found  # the scan sees them
    assert found <= set(ACTIONS), found - set(ACTIONS)
