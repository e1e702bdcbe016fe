"""SQLAlchemy 2 models of the platform (one metadata, valid on SQLite and PostgreSQL).

Samples are not stored one row per sample: a run's recording is a sequence of
:class:`RunChunk` rows, each holding its columns as packed arrays (see
:mod:`backend.services.recording_store`).
"""

from __future__ import annotations

import datetime as dt
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    Boolean,
    Date,
    DateTime,
    Float,
    ForeignKey,
    Index,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    text,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from backend.states import RUN_ACTIVE
from nmes import paper

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


COMPLETE_FRACTION = 0.95
"""A stopped run counts as complete when it ran at least this fraction of its planned duration
(the last 5 % of a 60 s run change its RMSE by little; a run stopped earlier does not count)."""
ONE_ACTIVE_RUN_WHERE = f"status IN ({', '.join(repr(s) for s in RUN_ACTIVE)})"
"""The run states during which a session holds its one run (``states.RUN_ACTIVE``; migration
0004 writes the same condition)."""


DEFAULT_TIMEZONE = "UTC"
"""A clinic's time zone until an admin sets it (IANA name)."""


def utcnow() -> dt.datetime:
    """The current time, timezone-aware UTC."""
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """Timezone-aware UTC datetimes on every backend (SQLite stores them naive)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Dialect) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        value = value.astimezone(dt.UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(
        self, value: dt.datetime | None, dialect: Dialect
    ) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC)


class Base(DeclarativeBase):
    """Declarative base with constraint names that Alembic batch mode can address."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        dt.datetime: UTCDateTime(), dict[str, Any]: JSON, list[Any]: JSON}


class Clinic(Base):
    """A clinic: users, devices and patients belong to one."""

    __tablename__ = "clinics"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    rest_between_runs_s: Mapped[float] = mapped_column(
        Float, default=paper.REST_BETWEEN_RUNS_S,
        server_default=str(int(paper.REST_BETWEEN_RUNS_S)))
    """The rest the server enforces between a stimulating run's end and the next
    identification or controlled run of a session (SPEC 2, step 7; the paper's 3 min)."""
    timezone: Mapped[str] = mapped_column(String(64), default=DEFAULT_TIMEZONE,
                                          server_default=DEFAULT_TIMEZONE)
    """The IANA time zone the clinic's pages show times in (migration 0012)."""
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class User(Base):
    """A person who logs in: role ``admin`` (sees every clinic) or ``clinician``."""

    __tablename__ = "users"
    id: Mapped[int] = mapped_column(primary_key=True)
    username: Mapped[str] = mapped_column(String(100), unique=True)
    password_hash: Mapped[str] = mapped_column(String(300))
    role: Mapped[str] = mapped_column(String(20))
    clinic_id: Mapped[int] = mapped_column(ForeignKey("clinics.id", ondelete="RESTRICT"),
                                           index=True)
    full_name: Mapped[str] = mapped_column(String(200), default="")
    is_active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class WebSession(Base):
    """A browser login: the cookie holds a random token, the table its SHA-256."""

    __tablename__ = "web_sessions"
    token_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    csrf_token: Mapped[str] = mapped_column(String(64))
    ip: Mapped[str] = mapped_column(String(64), default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[dt.datetime] = mapped_column()


class LoginThrottle(Base):
    """A fixed-window counter of failed password checks (``pair:``, ``addr:`` or ``user:``
    key); the row is also what concurrent logins of the key lock (see
    :mod:`backend.services.throttle`)."""

    __tablename__ = "login_throttle"
    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    attempts: Mapped[int] = mapped_column()
    """Failed password checks in the window (an attempt in flight is not one)."""
    window_start: Mapped[dt.datetime] = mapped_column(index=True)


class LoginCheck(Base):
    """A password check in flight, with the three counter keys it was admitted under; deleted
    when the check ends (a row older than ``throttle.CHECK_STALE_S`` was left by a killed
    process and no longer counts)."""

    __tablename__ = "login_checks"
    id: Mapped[int] = mapped_column(primary_key=True)
    pair_key: Mapped[str] = mapped_column(String(200))
    addr_key: Mapped[str] = mapped_column(String(200))
    user_key: Mapped[str] = mapped_column(String(200))
    started_at: Mapped[dt.datetime] = mapped_column(index=True)


class Device(Base):
    """A device bridge registered to a clinic, with its own revocable API token."""

    __tablename__ = "devices"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    clinic_id: Mapped[int] = mapped_column(ForeignKey("clinics.id", ondelete="RESTRICT"),
                                           index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    revoked_at: Mapped[dt.datetime | None] = mapped_column()
    last_seen_at: Mapped[dt.datetime | None] = mapped_column()
    last_state: Mapped[dict[str, Any] | None] = mapped_column()
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Patient(Base):
    """A pseudonymous patient (code as H1, P1 in the paper) of one clinic."""

    __tablename__ = "patients"
    __table_args__ = (UniqueConstraint("clinic_id", "code"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    clinic_id: Mapped[int] = mapped_column(ForeignKey("clinics.id", ondelete="RESTRICT"),
                                           index=True)
    code: Mapped[str] = mapped_column(String(40))
    condition: Mapped[str] = mapped_column(String(20))
    birth_year: Mapped[int | None] = mapped_column()
    sex: Mapped[str | None] = mapped_column(String(10))
    injury_level: Mapped[str | None] = mapped_column(String(20))
    injury_date: Mapped[dt.date | None] = mapped_column(Date)
    ais_grade: Mapped[str | None] = mapped_column(String(1))
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class TherapySession(Base):
    """One session of a patient, a state machine over the steps of SPEC section 2."""

    __tablename__ = "therapy_sessions"
    __table_args__ = (UniqueConstraint("patient_id", "number"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id", ondelete="RESTRICT"),
                                            index=True)
    number: Mapped[int] = mapped_column()
    state: Mapped[str] = mapped_column(String(20), default="setup")
    clinician_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    device_id: Mapped[int | None] = mapped_column(ForeignKey("devices.id", ondelete="SET NULL"))
    session_date: Mapped[dt.date] = mapped_column(Date)
    frequency_hz: Mapped[float | None] = mapped_column(Float)
    current_ma: Mapped[float | None] = mapped_column(Float)
    electrode: Mapped[str | None] = mapped_column(String(100))
    resting_angle_deg: Mapped[float | None] = mapped_column(Float)
    motor_point: Mapped[dict[str, Any] | None] = mapped_column()
    rho_min_us: Mapped[float | None] = mapped_column(Float)
    rho_max_us: Mapped[float | None] = mapped_column(Float)
    pw_upper_us: Mapped[float | None] = mapped_column(Float)
    comfort_0_10: Mapped[int | None] = mapped_column()
    """The patient's comfort rating of the session, 0 (no discomfort) to 10 (worst pain)."""
    clinician_notes: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    closed_at: Mapped[dt.datetime | None] = mapped_column()

    patient: Mapped[Patient] = relationship(lazy="joined")


class Run(Base):
    """One run: its plan, its life cycle and the summary of its recording."""

    __tablename__ = "runs"
    __table_args__ = (
        Index("ix_runs_device_status", "device_id", "status"),
        # at most one planned-or-active run per session, whatever the race (double click,
        # two tabs): the database refuses the second one (migration 0004)
        Index("uq_runs_one_active_per_session", "session_id", unique=True,
              sqlite_where=text(ONE_ACTIVE_RUN_WHERE), postgresql_where=text(ONE_ACTIVE_RUN_WHERE)),
    )
    id: Mapped[int] = mapped_column(primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id", ondelete="RESTRICT"),
                                            index=True)
    session_id: Mapped[int | None] = mapped_column(
        ForeignKey("therapy_sessions.id", ondelete="RESTRICT"), index=True)
    device_id: Mapped[int | None] = mapped_column(ForeignKey("devices.id", ondelete="SET NULL"))
    kind: Mapped[str] = mapped_column(String(20))
    role: Mapped[str | None] = mapped_column(String(20))
    reference: Mapped[str | None] = mapped_column(String(10))
    alpha1: Mapped[float | None] = mapped_column(Float)
    alpha2: Mapped[float | None] = mapped_column(Float)
    ks: Mapped[float | None] = mapped_column(Float)
    beta: Mapped[float | None] = mapped_column(Float)
    gains_source: Mapped[str | None] = mapped_column(String(20))
    tuning_result_id: Mapped[int | None] = mapped_column(
        ForeignKey("tuning_results.id", ondelete="SET NULL"))
    pw0_us: Mapped[float | None] = mapped_column(Float)
    pw_upper_us: Mapped[float] = mapped_column(Float)
    duration_s: Mapped[float] = mapped_column(Float)
    current_ma: Mapped[float | None] = mapped_column(Float)
    frequency_hz: Mapped[float | None] = mapped_column(Float)
    ts_s: Mapped[float] = mapped_column(Float)
    tau_s: Mapped[float | None] = mapped_column(Float)
    seed: Mapped[int | None] = mapped_column()
    rho_min_us: Mapped[float | None] = mapped_column(Float)
    rho_max_us: Mapped[float | None] = mapped_column(Float)
    mode: Mapped[str | None] = mapped_column(String(10))
    pw_us: Mapped[float | None] = mapped_column(Float)
    status: Mapped[str] = mapped_column(String(20), default="planned")
    stop_cause: Mapped[str | None] = mapped_column(String(40))
    stop_t_s: Mapped[float | None] = mapped_column(Float)
    stop_requested_at: Mapped[dt.datetime | None] = mapped_column()
    stop_request_cause: Mapped[str | None] = mapped_column(String(40))
    server_stop_cause: Mapped[str | None] = mapped_column(String(40))
    """Set when the server ended the run (the bridge's late chunks and report still count)."""
    device_seen_at: Mapped[dt.datetime | None] = mapped_column()
    """Last request of the run's device about it: the lease (docs/device-api.md)."""
    finish_report: Mapped[dict[str, Any] | None] = mapped_column()
    timing: Mapped[dict[str, Any] | None] = mapped_column()
    rho_result: Mapped[dict[str, Any] | None] = mapped_column()
    metrics: Mapped[dict[str, Any] | None] = mapped_column()
    columns: Mapped[list[Any] | None] = mapped_column()
    n_chunks: Mapped[int] = mapped_column(default=0)
    n_samples: Mapped[int] = mapped_column(default=0)
    source_name: Mapped[str | None] = mapped_column(String(200))
    comfort_0_10: Mapped[int | None] = mapped_column()
    """The patient's rating of this run, 0 (no discomfort) to 10 (worst pain)."""
    clinician_notes: Mapped[str | None] = mapped_column(Text)
    created_by_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    confirmed_by_id: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    confirmed_at: Mapped[dt.datetime | None] = mapped_column()
    claimed_at: Mapped[dt.datetime | None] = mapped_column()
    started_at: Mapped[dt.datetime | None] = mapped_column()
    ended_at: Mapped[dt.datetime | None] = mapped_column()
    finished_at: Mapped[dt.datetime | None] = mapped_column()
    voided_at: Mapped[dt.datetime | None] = mapped_column()
    """Set when an admin voids the run: kept, but out of training and the tables."""
    voided_by_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    void_reason: Mapped[str | None] = mapped_column(String(500))

    @property
    def complete(self) -> bool:
        """Whether the run reached its plan and counts as a result (docs/ui.md, Completeness).

        ``completed`` runs do; a ``stopped`` run does once its stop came at or after
        :data:`COMPLETE_FRACTION` of the planned duration (an automatic rho search never: its
        result is the search's end). Planned, running, cancelled runs do not.
        """
        if self.status == "completed":
            return True
        if self.status != "stopped" or self.stop_t_s is None or self.mode == "auto":
            return False
        return self.stop_t_s >= COMPLETE_FRACTION * self.duration_s - 1e-9


class RunChunk(Base):
    """A block of consecutive samples of a run, columns packed as little-endian arrays."""

    __tablename__ = "run_chunks"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"),
                                        primary_key=True)
    seq: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    n_samples: Mapped[int] = mapped_column()
    t0_s: Mapped[float] = mapped_column(Float)
    t1_s: Mapped[float] = mapped_column(Float)
    data: Mapped[bytes] = mapped_column(LargeBinary)
    digest: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class ModelVersion(Base):
    """A trained NARX model of a patient: metrics, opaque weights and lineage."""

    __tablename__ = "model_versions"
    __table_args__ = (UniqueConstraint("patient_id", "version"), UniqueConstraint("job_id"))
    id: Mapped[int] = mapped_column(primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id", ondelete="RESTRICT"),
                                            index=True)
    version: Mapped[int] = mapped_column()
    architecture: Mapped[str] = mapped_column(String(100), default="")
    ts_s: Mapped[float | None] = mapped_column(Float)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    weights: Mapped[bytes] = mapped_column(LargeBinary)
    weights_sha256: Mapped[str] = mapped_column(String(64))
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class ModelTrainingRun(Base):
    """Lineage: a recording a model version was trained on."""

    __tablename__ = "model_training_runs"
    model_id: Mapped[int] = mapped_column(ForeignKey("model_versions.id", ondelete="CASCADE"),
                                          primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="RESTRICT"),
                                        primary_key=True)


class TuningRecord(Base):
    """The IGA's ranked candidates for one reference, and the gains the clinician chose."""

    __tablename__ = "tuning_results"
    __table_args__ = (UniqueConstraint("job_id", "reference"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id", ondelete="RESTRICT"),
                                            index=True)
    session_id: Mapped[int | None] = mapped_column(
        ForeignKey("therapy_sessions.id", ondelete="RESTRICT"), index=True)
    model_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.id", ondelete="SET NULL"))
    reference: Mapped[str] = mapped_column(String(10))
    settings: Mapped[dict[str, Any]] = mapped_column(default=dict)
    candidates: Mapped[list[Any]] = mapped_column(default=list)
    chosen_index: Mapped[int | None] = mapped_column()
    chosen_gains: Mapped[dict[str, Any] | None] = mapped_column()
    chosen_by_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    chosen_at: Mapped[dt.datetime | None] = mapped_column()
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Job(Base):
    """A background job (training, tuning) run by a worker; cancelled through its row."""

    __tablename__ = "jobs"
    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(40))
    state: Mapped[str] = mapped_column(String(20), default="queued", index=True)
    progress: Mapped[dict[str, Any]] = mapped_column(default=dict)
    result: Mapped[dict[str, Any] | None] = mapped_column()
    error: Mapped[str | None] = mapped_column(Text)
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    requested_by_id: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"))
    patient_id: Mapped[int | None] = mapped_column(
        ForeignKey("patients.id", ondelete="RESTRICT"), index=True)
    session_id: Mapped[int | None] = mapped_column(
        ForeignKey("therapy_sessions.id", ondelete="RESTRICT"))
    celery_task_id: Mapped[str | None] = mapped_column(String(200))
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    dedup_key: Mapped[str | None] = mapped_column(String(200), unique=True)
    worker: Mapped[str | None] = mapped_column(String(200))
    attempts: Mapped[int] = mapped_column(default=0)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column()
    finished_at: Mapped[dt.datetime | None] = mapped_column()
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class AuditEntry(Base):
    """One audited access; ``hash`` = SHA-256 of ``prev_hash`` and this row's content."""

    __tablename__ = "audit_log"
    id: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    at: Mapped[dt.datetime] = mapped_column()
    actor_kind: Mapped[str] = mapped_column(String(20))
    actor_id: Mapped[int | None] = mapped_column()
    actor_name: Mapped[str] = mapped_column(String(200), default="")
    action: Mapped[str] = mapped_column(String(20))
    resource: Mapped[str] = mapped_column(String(40))
    resource_id: Mapped[str] = mapped_column(String(40), default="")
    patient_id: Mapped[int | None] = mapped_column(index=True)
    ip: Mapped[str] = mapped_column(String(64), default="")
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)
    prev_hash: Mapped[str] = mapped_column(String(64))
    hash: Mapped[str] = mapped_column(String(64))


class AuditHead(Base):
    """A single row: the last entry of the chain; updating it first serialises appenders."""

    __tablename__ = "audit_head"
    id: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    last_id: Mapped[int] = mapped_column(default=0)
    last_hash: Mapped[str] = mapped_column(String(64))
