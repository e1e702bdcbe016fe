"""Login throttling against a real server (uvicorn in a thread, requests from many threads):
atomic counters of failed checks only, checks in flight, trusted proxies, no lock-out of a user
from elsewhere or of a clinic behind one address, spraying, purging."""

from __future__ import annotations

import datetime as dt
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import pytest
import uvicorn
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.models import AuditEntry, LoginCheck, LoginThrottle, User, utcnow
from backend.services import accounts
from backend.settings import Settings
from tests.api.world import PASSWORD, World
from tests.support import free_port

LOGIN = "/api/v1/auth/login"


@pytest.fixture
def live_url(world: World) -> Iterator[str]:
    """``world.app`` served by uvicorn on a free loopback port (in a thread of this process)."""
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(world.app, host="127.0.0.1", port=port,
                                           log_level="warning", lifespan="off",
                                           proxy_headers=False))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "server did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=30)


@pytest.fixture
def settings(world: World) -> Iterator[Any]:
    """Change the app's settings for one test (restored after)."""
    original = world.app.state.settings

    def change(**update: Any) -> Settings:
        world.app.state.settings = original.model_copy(update=update)
        return world.app.state.settings  # type: ignore[no-any-return]

    yield change
    world.app.state.settings = original


def attempt(url: str, username: str, password: str, forwarded_for: str | None = None) -> int:
    headers = {"X-Forwarded-For": forwarded_for} if forwarded_for else {}
    # a busy server sheds logins (503, nothing counted): retried as told, for up to 3 min (30
    # parallel logins on a loaded 2-core machine can be shed more than 30 times in a row)
    deadline = time.monotonic() + 180.0
    while True:
        r = httpx.post(url + LOGIN, json={"username": username, "password": password},
                       headers=headers, timeout=60)
        if r.status_code != 503 or time.monotonic() > deadline:
            return r.status_code
        time.sleep(float(r.headers["retry-after"]))


def audit_count(db: Session, action: str) -> int:
    db.expire_all()
    return int(db.scalar(select(func.count()).select_from(AuditEntry)
                         .where(AuditEntry.action == action)) or 0)


# a uvicorn server and many Argon2 checks; tests/api/test_auth.py throttles logins in process
@pytest.mark.slow
def test_parallel_wrong_passwords_reach_at_most_five_password_checks(
        live_url: str, db: Session, monkeypatch: pytest.MonkeyPatch) -> None:
    hasher = accounts.password_hasher()
    checks: list[int] = []
    real_verify = hasher.verify

    def counting_verify(*args: Any, **kwargs: Any) -> bool:
        checks.append(1)
        return real_verify(*args, **kwargs)

    monkeypatch.setattr(hasher, "verify", counting_verify)
    with ThreadPoolExecutor(max_workers=30) as pool:
        codes = list(pool.map(lambda _: attempt(live_url, "clin_a", "wrong"), range(30)))
    assert sorted(codes) == [401] * 5 + [429] * 25
    assert len(checks) == 5
    assert audit_count(db, "login_failed") == 5 and audit_count(db, "login_throttled") == 25
    r = httpx.post(live_url + LOGIN, json={"username": "clin_a", "password": PASSWORD})
    body = r.json()
    assert r.status_code == 429 and len(checks) == 5  # refused unchecked, right or wrong
    assert body["detail"].startswith("too many failed logins for 'clin_a' from this address "
                                     "(127.0.0.1): 5 failed password checks within 15 min "
                                     "(the limit is 5); this attempt was not checked, try "
                                     "again in ")
    assert body["failures"] == 5 and body["limit"] == 5
    assert 0 < int(r.headers["retry-after"]) <= 900 and body["retry_after_s"] <= 900


# a uvicorn server and many Argon2 checks; tests/api/test_auth.py throttles logins in process
@pytest.mark.slow
def test_forwarded_for_counts_only_from_a_trusted_proxy(live_url: str, db: Session,
                                                        settings: Any) -> None:
    # not configured: the header is ignored, the address is the socket's
    assert attempt(live_url, "clin_a", "wrong", forwarded_for="198.51.100.7") == 401
    settings(trusted_proxies=Settings(NMES_TRUSTED_PROXIES="127.0.0.1").trusted_proxies)
    for _ in range(5):
        assert attempt(live_url, "clin_a", "wrong", forwarded_for="198.51.100.7") == 401
    assert attempt(live_url, "clin_a", PASSWORD, forwarded_for="198.51.100.7") == 429
    # the attacker's address is throttled, the user at their own workstation is not
    assert attempt(live_url, "clin_a", PASSWORD, forwarded_for="203.0.113.5") == 200
    db.expire_all()
    rows = db.scalars(select(AuditEntry).where(AuditEntry.action.like("login%"))
                      .order_by(AuditEntry.id)).all()
    assert [r.ip for r in rows] == ["127.0.0.1"] + ["198.51.100.7"] * 6 + ["203.0.113.5"]
    assert rows[-1].action == "login" and rows[-1].actor_name == "clin_a"
    assert rows[-2].action == "login_throttled" and rows[-2].detail["username"] == "clin_a"


# a uvicorn server and many Argon2 checks; tests/api/test_auth.py throttles logins in process
@pytest.mark.slow
def test_many_addresses_meet_the_per_user_ceiling(live_url: str, settings: Any) -> None:
    settings(trusted_proxies=Settings(NMES_TRUSTED_PROXIES="127.0.0.1").trusted_proxies,
             login_max_failures_per_user=8)
    addresses = [f"198.51.100.{i}" for i in range(1, 5)]
    with ThreadPoolExecutor(max_workers=8) as pool:
        codes = list(pool.map(lambda a: attempt(live_url, "clin_a", "wrong", a),
                              [a for a in addresses for _ in range(3)]))
    assert codes.count(401) == 8 and codes.count(429) == 4
    assert attempt(live_url, "clin_a", PASSWORD, "203.0.113.5") == 429  # the ceiling holds
    assert attempt(live_url, "admin", PASSWORD, "203.0.113.5") == 200  # for that user only


# a uvicorn server and many Argon2 checks; tests/api/test_auth.py throttles logins in process
@pytest.mark.slow
def test_password_spraying_is_limited_per_address(live_url: str, settings: Any) -> None:
    settings(login_max_failures_per_address=6)
    codes = [attempt(live_url, f"user{i}", "Winter2026!") for i in range(8)]
    assert codes == [401] * 6 + [429] * 2
    assert attempt(live_url, "clin_a", PASSWORD) == 429  # this address is done for the window


# a uvicorn server and many Argon2 checks; tests/api/test_auth.py throttles logins in process
@pytest.mark.slow
def test_a_right_password_clears_the_pair_and_old_windows_are_purged(
        live_url: str, db: Session) -> None:
    for _ in range(4):
        assert attempt(live_url, "clin_a", "wrong") == 401
    assert attempt(live_url, "clin_a", PASSWORD) == 200
    db.expire_all()
    keys = {r.key: r.attempts for r in db.scalars(select(LoginThrottle))}
    assert "pair:127.0.0.1|clin_a" not in keys
    # the user's own typos are forgiven at the address, not on the username's ceiling
    assert keys["user:clin_a"] == 4 and keys["addr:127.0.0.1"] == 0
    old = utcnow() - dt.timedelta(hours=2)
    db.add(LoginThrottle(key="pair:192.0.2.1|someone", attempts=5, window_start=old))
    db.execute(LoginThrottle.__table__.update().where(LoginThrottle.key == "user:clin_a")
               .values(window_start=old))
    db.commit()
    assert attempt(live_url, "clin_a", "wrong") == 401
    db.expire_all()
    keys = {r.key: r.attempts for r in db.scalars(select(LoginThrottle))}
    assert "pair:192.0.2.1|someone" not in keys  # purged
    assert keys["user:clin_a"] == 1  # a stale window starts again


def add_users(db: Session, n: int, hashed: str) -> list[str]:
    """``n`` clinicians of the world's clinic A (password :data:`PASSWORD`)."""
    clinic_id = db.scalar(select(User.clinic_id).where(User.username == "clin_a"))
    names = [f"clin_{i:02d}" for i in range(n)]
    db.add_all([User(username=u, password_hash=hashed, role="clinician", clinic_id=clinic_id)
                for u in names])
    db.commit()
    return names


# a uvicorn server and 28 Argon2 checks
@pytest.mark.slow
def test_parallel_right_logins_are_never_counted_as_failures(
        live_url: str, db: Session, password_hash: str) -> None:
    # a clinic behind one address: 20 clinicians at once (the address limit is 20)
    names = add_users(db, 20, password_hash)
    with ThreadPoolExecutor(max_workers=20) as pool:
        codes = list(pool.map(lambda u: attempt(live_url, u, PASSWORD), names))
    assert codes == [200] * 20
    # one user's 8 parallel logins (tabs, a double click): the pair limit is 5
    with ThreadPoolExecutor(max_workers=8) as pool:
        codes = list(pool.map(lambda _: attempt(live_url, "clin_a", PASSWORD), range(8)))
    assert codes == [200] * 8
    db.expire_all()
    assert all(r.attempts == 0 for r in db.scalars(select(LoginThrottle)))
    assert sum(r.key.startswith("ok:") for r in db.scalars(select(LoginThrottle))) == 21
    assert db.scalar(select(func.count()).select_from(LoginCheck)) == 0
    assert audit_count(db, "login") == 28 and audit_count(db, "login_throttled") == 0


# a uvicorn server and 20 Argon2 checks
@pytest.mark.slow
def test_a_clinic_behind_one_address_is_not_locked_out_by_failures(
        live_url: str, db: Session, settings: Any, password_hash: str) -> None:
    settings(login_max_failures_per_address=6)
    names = add_users(db, 7, password_hash)
    for user in names[:6]:  # six typos, each followed by the right password
        assert attempt(live_url, user, "typo") == 401
        assert attempt(live_url, user, PASSWORD) == 200
    assert attempt(live_url, names[6], PASSWORD) == 200  # their typos were forgiven
    # spraying usernames that never log in: the address fills up...
    codes = [attempt(live_url, f"nobody{i}", "Winter2026!") for i in range(7)]
    assert codes == [401] * 6 + [429]
    assert attempt(live_url, "clin_a", PASSWORD) == 429  # a user new to this address: refused
    # ...but clinicians who logged in from it before still get in (their pair limit holds)
    with ThreadPoolExecutor(max_workers=7) as pool:
        assert list(pool.map(lambda u: attempt(live_url, u, PASSWORD), names)) == [200] * 7
    for _ in range(5):
        assert attempt(live_url, names[0], "guess") == 401
    assert attempt(live_url, names[0], PASSWORD) == 429


# a uvicorn server, a login waiting on checks in flight
@pytest.mark.slow
def test_a_login_waits_for_checks_in_flight_and_ignores_those_of_killed_processes(
        live_url: str, db: Session) -> None:
    keys = {"pair_key": "pair:127.0.0.1|clin_a", "addr_key": "addr:127.0.0.1",
            "user_key": "user:clin_a"}
    # five checks of a process killed two minutes ago: they no longer count
    db.add_all([LoginCheck(**keys, started_at=utcnow() - dt.timedelta(minutes=2))
                for _ in range(5)])
    db.commit()
    assert attempt(live_url, "clin_a", PASSWORD) == 200
    db.expire_all()
    assert db.scalar(select(func.count()).select_from(LoginCheck)) == 0  # purged
    # five checks in flight now (another process): the login waits for them to end
    db.add_all([LoginCheck(**keys, started_at=utcnow()) for _ in range(5)])
    db.commit()
    with ThreadPoolExecutor(max_workers=1) as pool:
        login = pool.submit(attempt, live_url, "clin_a", PASSWORD)
        time.sleep(0.5)
        assert not login.done()
        db.execute(LoginCheck.__table__.delete())  # they end: right passwords
        db.commit()
        assert login.result(timeout=60) == 200
