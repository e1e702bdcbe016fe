"""The API tests' world and its fixtures: one database per test session (and xdist worker),
emptied after every test; SQLite by default, PostgreSQL with NMES_TEST_DATABASE_URL.

The schema is created by ``alembic upgrade head``, so every test also exercises the migration.
Tests import the helpers (:class:`World`, :func:`chunk_body`, :func:`user_client`, ...) from
here; ``tests/api/conftest.py`` and ``tests/browser/conftest.py`` expose the fixtures.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from alembic import command
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.app import create_app
from backend.auth import CSRF_COOKIE, CSRF_HEADER, SESSION_COOKIE
from backend.models import Base, User
from backend.services import accounts, patients, runs, sessions
from backend.settings import Settings
from tests.support import alembic_config, fresh_database

PASSWORD = "correct horse battery"


@pytest.fixture(scope="session")
def database_url(tmp_path_factory: pytest.TempPathFactory,
                 worker_id: str) -> Iterator[str]:
    """A fresh database for this test session and xdist worker."""
    with fresh_database(tmp_path_factory.mktemp("db") / "api.sqlite3",
                        f"nmes_api_{worker_id}_{os.getpid()}") as url:
        yield url


@pytest.fixture(scope="session")
def migrated_url(database_url: str) -> str:
    """The test database at ``alembic upgrade head``."""
    command.upgrade(alembic_config(database_url), "head")
    return database_url


@pytest.fixture(scope="session")
def app(migrated_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[FastAPI]:
    """The app on the test database (no Redis: in-process live fan-out)."""
    with pytest.MonkeyPatch.context() as env:
        # queued jobs are sent to the embedded broker's folders: keep them out of the checkout
        env.setenv("NMES_DATA_DIR", str(tmp_path_factory.mktemp("data")))
        application = create_app(Settings(DATABASE_URL=migrated_url, SECRET_KEY="test-secret",
                                          REDIS_URL=None, CELERY_BROKER_URL=None,
                                          NMES_AUDIT_CHECKPOINT_S=0))
        yield application
        application.state.engine.dispose()


def _truncate(app: FastAPI) -> None:
    # DELETE in dependency order: much faster than TRUNCATE on PostgreSQL for tiny tables
    with app.state.engine.begin() as conn:
        for table in reversed(Base.metadata.sorted_tables):
            conn.execute(table.delete())
    app.state.settings.audit_anchor_path.unlink(missing_ok=True)  # the chain starts again


@pytest.fixture(autouse=True)
def _clean(request: pytest.FixtureRequest) -> Iterator[None]:
    """Empty every table after each test that used the app."""
    yield
    if "app" in request.fixturenames:
        _truncate(request.getfixturevalue("app"))


@pytest.fixture
def db(app: FastAPI) -> Iterator[Session]:
    """A session on the test database (commit what the test sets up)."""
    with app.state.sessionmaker() as session:
        yield session


@pytest.fixture(scope="session")
def password_hash() -> str:
    """One real Argon2 hash of PASSWORD, computed once (hashing costs ~0.1-0.3 s)."""
    return accounts.password_hasher().hash(PASSWORD)


@dataclass
class World:
    """Two clinics with users and devices, a patient of clinic A with a session and a run."""

    app: FastAPI
    ids: dict[str, int]
    tokens: dict[str, str]
    clients: dict[str, TestClient]

    def client(self, who: str) -> TestClient:
        """A client acting as ``who`` (anon, clinician, other_clinician, admin (platform),
        clinic_admin (of clinic B), device, other_device)."""
        return self.clients[who]


def user_client(app: FastAPI, db: Session, user: User) -> TestClient:
    """A client with a browser session of ``user`` (cookies + CSRF header)."""
    login = accounts.open_session(db, user=user, ip="testclient", max_age_s=3600)
    client = TestClient(app)
    client.cookies.set(SESSION_COOKIE, login.session_token)
    client.cookies.set(CSRF_COOKIE, login.csrf_token)
    client.headers[CSRF_HEADER] = login.csrf_token
    return client


def device_client(app: FastAPI, token: str) -> TestClient:
    """A client authenticated with a device token."""
    client = TestClient(app)
    client.headers["Authorization"] = f"Bearer {token}"
    return client


def _user(db: Session, username: str, role: str, clinic_id: int, password_hash: str) -> User:
    user = User(username=username, password_hash=password_hash, role=role, clinic_id=clinic_id)
    db.add(user)
    db.flush()
    return user


@pytest.fixture
def world(app: FastAPI, db: Session, password_hash: str) -> World:
    """Clinics A and B; a platform admin (``admin``, of A); the clinic admin of B
    (``clinic_admin``); clinicians of A and B; devices of A and B; patient H1 of A
    with a session set up on device A (at the rho step) and a confirmed rho-test run."""
    clinic_a = accounts.create_clinic(db, name="Clinic A")
    clinic_b = accounts.create_clinic(db, name="Clinic B")
    admin = _user(db, "admin", "platform_admin", clinic_a.id, password_hash)
    clinic_admin = _user(db, "admin_b", "admin", clinic_b.id, password_hash)
    clin = _user(db, "clin_a", "clinician", clinic_a.id, password_hash)
    other = _user(db, "clin_b", "clinician", clinic_b.id, password_hash)
    dev_a, tok_a = accounts.create_device(db, name="bridge A", clinic_id=clinic_a.id)
    dev_b, tok_b = accounts.create_device(db, name="bridge B", clinic_id=clinic_b.id)
    patient = patients.create_patient(db, clinic_id=clinic_a.id,
                                      fields={"code": "H1", "condition": "healthy"})
    s = sessions.create_session(db, patient=patient, clinician_id=clin.id)
    sessions.setup(db, session=s, frequency_hz=25, current_ma=80, electrode="50x90 mm",
                   resting_angle_deg=0.0, device_id=dev_a.id)
    sessions.record_motor_point(db, session=s, motor_point={"description": "vastus medialis"})
    run = runs.plan_run(db, session=s, kind="rho_test", created_by_id=clin.id,
                        params={"mode": "single", "pw_us": 150.0, "pw_upper_us": 300.0})
    runs.confirm_run(db, run=run, user_id=clin.id)
    clients = {
        "anon": TestClient(app),
        "clinician": user_client(app, db, clin),
        "other_clinician": user_client(app, db, other),
        "admin": user_client(app, db, admin),
        "clinic_admin": user_client(app, db, clinic_admin),
        "device": device_client(app, tok_a),
        "other_device": device_client(app, tok_b),
    }
    db.commit()
    ids = {"clinic_a": clinic_a.id, "clinic_b": clinic_b.id, "admin": admin.id,
           "clinic_admin": clinic_admin.id,
           "clinician": clin.id, "other_clinician": other.id, "device": dev_a.id,
           "other_device": dev_b.id, "patient": patient.id, "session": s.id, "run": run.id}
    return World(app=app, ids=ids, tokens={"device": tok_a, "other_device": tok_b},
                 clients=clients)


def chunk_body(t0_s: float, n: int, ts_s: float = 0.005, pw_us: float = 150.0,
               **extra: list[float]) -> dict[str, Any]:
    """A valid chunk of ``n`` samples from ``t0_s``."""
    t = [round(t0_s + k * ts_s, 6) for k in range(n)]
    body: dict[str, Any] = {"t_s": t, "ref_deg": [10.0] * n,
                            "angle_deg": [0.01 * k for k in range(n)], "pw_us": [pw_us] * n}
    if extra:
        body["extra"] = extra
    return body


def claim_and_start(world: World) -> dict[str, Any]:
    """Device A claims the world's confirmed run and reports it started; the plan."""
    dev = world.client("device")
    r = dev.get("/api/v1/device/runs/next")
    assert r.status_code == 200, r.text
    plan = r.json()
    assert plan["run_id"] == world.ids["run"]
    assert dev.post(f"/api/v1/device/runs/{plan['run_id']}/started", json={}).status_code == 200
    return plan
