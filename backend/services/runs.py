"""Runs: planning by the clinician, execution by the device bridge, chunks and metrics.

Life cycle: ``planned`` -> ``confirmed`` (clinician) -> ``claimed`` (bridge) -> ``running`` ->
``ending`` (finish reported, chunks still missing) -> ``completed`` | ``stopped``; a run stopped
before the bridge claimed it becomes ``cancelled``. A run is finished once the bridge has
reported finish and all its chunks are stored; its metrics are computed then.
"""

from __future__ import annotations

import datetime as dt
import random
from collections.abc import Mapping, Sequence
from typing import Any, cast

from sqlalchemy import (
    BindParameter,
    Row,
    Table,
    bindparam,
    insert,
    select,
    union_all,
    update,
)
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import set_committed_value

from backend import audit
from backend.db import lock_for_write
from backend.errors import ConflictError, InvalidError, NotFoundError
from backend.models import Clinic, Run, RunChunk, TherapySession, TuningRecord, utcnow
from backend.services import recording_store as store
from backend.services.sessions import require_state
from backend.states import RUN_ACTIVE, RUN_FINISHED, RUN_ON_DEVICE, RUN_TERMINAL
from nmes.control import DEFAULT_TAU_S, STIMULATOR_PW_LIMIT_US, RiseGains
from nmes.metrics import pearson_corr, run_metrics
from nmes.paper import (
    CONTROL_TS_S,
    IDENTIFICATION_RUN_S,
    OPEN_LOOP_TS_S,
    REST_BETWEEN_RUNS_S,
    THETA_MIN_DEG,
)
from nmes.protocols import rho_search_plan_s
from nmes.references import RUN_DURATION_S, STEP_DEG

KIND_STATE = {"rho_test": "rho_tests", "identification": "identification",
              "controlled": "controlled"}
IDENTIFICATION_DURATION_S = IDENTIFICATION_RUN_S
RHO_STEP_S = 4.0
RHO_AUTO_MAX_S = rho_search_plan_s()
"""Planned length of the automatic rho search: its steps and the rests between them."""
TERMINAL = RUN_TERMINAL
TIME_MARGIN_S = 1.0


def get_run(db: Session, *, run_id: int, for_update: bool = False) -> Run:
    """The run or 404 (``for_update`` locks its row on PostgreSQL; see :func:`lock_run`)."""
    stmt = select(Run).where(Run.id == run_id)
    if for_update:
        stmt = stmt.with_for_update()
    run = db.scalar(stmt.execution_options(populate_existing=True))
    if run is None:
        raise NotFoundError(f"run {run_id} does not exist")
    return run


def lock_run(db: Session, *, run_id: int) -> Run:
    """The run, re-read under its write lock, held until the transaction ends.

    Every write of a run (chunks, finish, start, stop, finalisation) takes this lock first and
    makes its checks after it, so two writes of one run never interleave: a row lock
    (``SELECT ... FOR UPDATE``) on PostgreSQL, the database's write lock (``BEGIN IMMEDIATE``)
    on SQLite. The object in the session is refreshed in place.
    """
    lock_for_write(db)
    return get_run(db, run_id=run_id, for_update=True)


def list_runs(db: Session, *, session_id: int) -> list[Run]:
    """A session's runs in planning order."""
    return list(db.scalars(select(Run).where(Run.session_id == session_id).order_by(Run.id)))


def _session_ready(db: Session, session: TherapySession, kind: str) -> None:
    require_state(session, KIND_STATE[kind])
    if session.device_id is None:
        raise ConflictError(f"session {session.id} has no device: choose one at setup")
    active = active_run_id(db, session_id=session.id)
    if active:
        raise _busy(session.id, active)


SYSTEM_ACTOR = audit.Actor(kind="system", id=None, name="run planning")
RESTED_KINDS = ("identification", "controlled")
"""The runs that wait for the clinic's rest after the session's last stimulating run (a rho
search rests between its own steps on the bridge; a single rho step is 4 s)."""


def rest_left_s(db: Session, *, session: TherapySession,
                now: dt.datetime | None = None) -> tuple[float, Run | None]:
    """Seconds of the clinic's rest still to pass before the session's next identification or
    controlled run (0 when rested), and the run that stimulated last (None if none did).

    The rest follows the stimulation the muscle had: the clinic's whole rest after a run that
    ran its planned duration, that share of it after one that ended early."""
    last = db.scalars(select(Run).where(
        Run.session_id == session.id, Run.status.in_(RUN_FINISHED), Run.n_samples > 0)
        .order_by(Run.id.desc()).limit(1)).first()
    if last is None:
        return 0.0, None
    ended = last.ended_at or last.finished_at
    if ended is None:
        return 0.0, last
    ran_s = min(float(last.duration_s), float(last.n_samples) * float(last.ts_s))
    rest_s = clinic_rest_s(db, session) * min(1.0, ran_s / float(last.duration_s))
    passed_s = ((now or utcnow()) - ended).total_seconds()
    return max(0.0, rest_s - passed_s), last


def clinic_rest_s(db: Session, session: TherapySession) -> float:
    """The rest between runs of the session's clinic (s)."""
    rest = db.scalar(select(Clinic.rest_between_runs_s).where(
        Clinic.id == session.patient.clinic_id))
    return float(rest if rest is not None else REST_BETWEEN_RUNS_S)


def _require_rest(db: Session, session: TherapySession, kind: str, override: Any,
                  actor: audit.Actor | None) -> None:
    """409 naming the time left while the clinic's rest since the last stimulation runs; a
    clinician's reason (``rest_override_reason``) lets the run start sooner, audited."""
    left_s, last = rest_left_s(db, session=session)
    if left_s <= 0 or last is None:
        return
    rest_s = clinic_rest_s(db, session)
    reason = override.strip() if isinstance(override, str) else ""
    if not reason:
        raise ConflictError(
            f"the patient rests {rest_s:.0f} s between runs (that share of it after a run "
            f"that ended early): {left_s:.0f} s left since run "
            f"{last.id} ended; plan the {kind} run then, or give rest_override_reason to start "
            "sooner", rest_left_s=round(left_s, 1), rest_s=rest_s, last_run_id=last.id)
    audit.record(db, actor=actor or SYSTEM_ACTOR, action="override_rest",
                 resource="session", resource_id=session.id, patient_id=session.patient_id,
                 detail={"kind": kind, "rest_left_s": round(left_s, 1), "rest_s": rest_s,
                         "reason": reason[:500], "last_run_id": last.id})


def active_run_id(db: Session, *, session_id: int) -> int | None:
    """The session's planned-or-active run (at most one: a unique index holds it)."""
    return db.scalar(select(Run.id).where(Run.session_id == session_id,
                                          Run.status.in_(RUN_ACTIVE)).limit(1))


def _busy(session_id: int, run_id: int | None) -> ConflictError:
    return ConflictError(f"run {run_id} of session {session_id} is not finished yet (planned or "
                         "running): stop or finish it before planning another", run_id=run_id)


def _chosen_gains(db: Session, session: TherapySession, reference: str,
                  tuning_result_id: int | None) -> tuple[dict[str, float], int]:
    stmt = select(TuningRecord).where(TuningRecord.session_id == session.id,
                                      TuningRecord.reference == reference,
                                      TuningRecord.chosen_gains.is_not(None))
    if tuning_result_id is not None:
        stmt = stmt.where(TuningRecord.id == tuning_result_id)
    tr = db.scalar(stmt.order_by(TuningRecord.chosen_at.desc()).limit(1))
    if tr is None or tr.chosen_gains is None:
        raise ConflictError(f"session {session.id} has no tuned gains chosen for the {reference} "
                            "reference: choose a candidate, or plan the run with empirical gains")
    return dict(tr.chosen_gains), tr.id


def plan_run(
    db: Session, *, session: TherapySession, kind: str, created_by_id: int | None,
    params: Mapping[str, Any], actor: audit.Actor | None = None,
) -> Run:
    """Plan a run of ``kind`` in the step of the session that allows it.

    ``params`` by kind: rho_test ``mode`` (single|auto), ``pw_us`` (single), ``pw_upper_us``;
    identification ``seed``, ``duration_s``; controlled ``reference``, ``gains_source``,
    ``gains`` (empirical), ``tuning_result_id`` (tuned), ``duration_s``, ``tau_s``;
    identification and controlled runs wait for the clinic's rest after the session's last
    stimulating run (409 naming the time left) unless ``rest_override_reason`` says why not,
    which ``actor`` is audited for.
    """
    if kind not in KIND_STATE:
        raise InvalidError(f"kind must be one of {', '.join(KIND_STATE)}, got {kind!r}")
    _session_ready(db, session, kind)
    if kind in RESTED_KINDS:
        _require_rest(db, session, kind, params.get("rest_override_reason"), actor)
    condition = session.patient.condition
    run = Run(patient_id=session.patient_id, session_id=session.id, device_id=session.device_id,
              kind=kind, current_ma=session.current_ma, frequency_hz=session.frequency_hz,
              created_by_id=created_by_id, status="planned")
    if kind == "rho_test":
        _plan_rho_test(run, params)
    elif kind == "identification":
        _plan_identification(run, session, condition, params)
    else:
        _plan_controlled(db, run, session, condition, params)
    db.add(run)
    try:
        db.flush()
    except IntegrityError:
        # a concurrent plan of the same session won the race (double click, second tab): the
        # unique index uq_runs_one_active_per_session refused this one
        db.rollback()
        raise _busy(session.id, active_run_id(db, session_id=session.id)) from None
    return run


def _plan_rho_test(run: Run, params: Mapping[str, Any]) -> None:
    mode = params.get("mode") or "single"
    upper = float(params.get("pw_upper_us") or STIMULATOR_PW_LIMIT_US)
    if not 0 < upper <= STIMULATOR_PW_LIMIT_US:
        raise InvalidError(f"pw_upper_us must be in (0, {STIMULATOR_PW_LIMIT_US:g}] us")
    run.mode, run.pw_upper_us, run.ts_s = mode, upper, OPEN_LOOP_TS_S
    if mode == "single":
        pw = params.get("pw_us")
        if pw is None or not 0 < float(pw) <= upper:
            raise InvalidError(f"a single rho step needs pw_us in (0, {upper:g}] us")
        # SPEC s.2: open-loop steps of 4 s each; a longer one is never planned
        run.pw_us, run.duration_s = float(pw), _duration(params, RHO_STEP_S, max_s=RHO_STEP_S)
    elif mode == "auto":
        run.duration_s = _duration(params, RHO_AUTO_MAX_S, max_s=RHO_AUTO_MAX_S)
    else:
        raise InvalidError(f"rho_test mode must be 'single' or 'auto', got {mode!r}")


def _plan_identification(run: Run, session: TherapySession, condition: str,
                         params: Mapping[str, Any]) -> None:
    assert session.rho_min_us is not None and session.rho_max_us is not None
    assert session.pw_upper_us is not None
    run.role = "identification"
    run.rho_min_us = session.rho_min_us
    run.rho_max_us = min(session.rho_max_us, session.pw_upper_us)
    run.pw_upper_us = session.pw_upper_us
    run.ts_s = OPEN_LOOP_TS_S
    run.duration_s = _duration(params, IDENTIFICATION_DURATION_S[condition])
    seed = params.get("seed")
    run.seed = int(seed) if seed is not None else random.SystemRandom().randrange(2**31)


def _duration(params: Mapping[str, Any], default_s: float, max_s: float | None = None) -> float:
    d = params.get("duration_s")
    if d is None:
        return default_s
    limit = 2 * default_s if max_s is None else max_s
    if not 0 < float(d) <= limit:
        raise InvalidError(f"duration_s must be in (0, {limit:g}] s, got {d}")
    return float(d)


def _plan_controlled(db: Session, run: Run, session: TherapySession, condition: str,
                     params: Mapping[str, Any]) -> None:
    reference = params.get("reference")
    if reference not in ("sine", "step"):
        raise InvalidError("a controlled run needs reference 'sine' or 'step'")
    source = params.get("gains_source") or "tuned"
    if source == "tuned":
        gains, run.tuning_result_id = _chosen_gains(db, session, reference,
                                                    params.get("tuning_result_id"))
    elif source == "empirical":
        gains = params.get("gains") or {}
        if not gains:
            raise InvalidError("empirical gains_source needs gains {alpha1, alpha2, ks, beta}")
    else:
        raise InvalidError(f"gains_source must be 'tuned' or 'empirical', got {source!r}")
    try:
        g = RiseGains(float(gains["alpha1"]), float(gains["alpha2"]), float(gains["ks"]),
                      float(gains["beta"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidError(f"gains: {exc}") from None
    run.alpha1, run.alpha2, run.ks, run.beta = g.as_tuple()
    run.reference, run.gains_source, run.role = reference, source, source
    assert session.pw_upper_us is not None
    run.pw0_us, run.pw_upper_us = session.rho_min_us, session.pw_upper_us
    run.duration_s = _duration(params, RUN_DURATION_S[condition])
    run.ts_s = CONTROL_TS_S
    tau = params.get("tau_s")
    run.tau_s = DEFAULT_TAU_S if tau is None else float(tau)


def confirm_run(db: Session, *, run: Run, user_id: int) -> Run:
    """The clinician's confirmation: no run starts without it.

    Idempotent: confirming a run that is confirmed already (a double click, a retried
    request) answers the run as it is.
    """
    run = lock_run(db, run_id=run.id)
    if run.confirmed_at is not None and run.status in RUN_ACTIVE:
        return run
    if run.status != "planned":
        raise ConflictError(f"run {run.id} is {run.status}: only a planned run can be confirmed")
    run.status, run.confirmed_at, run.confirmed_by_id = "confirmed", utcnow(), user_id
    db.flush()
    return run


def request_stop(db: Session, *, run: Run, cause: str = "browser_stop") -> Run:
    """Stop a run that is not final: cancelled if not yet claimed; a claimed or running run
    gets a stop flag its bridge's commands poll answers (the run sweeper ends it if the bridge
    has not reported within the stop grace); an ``ending`` run ends now with what is stored."""
    run = lock_run(db, run_id=run.id)
    if run.status in ("claimed", "running"):
        if run.stop_requested_at is None:
            run.stop_requested_at, run.stop_request_cause = utcnow(), cause
        db.flush()
    elif not end_run(db, run=run, cause=cause):
        raise ConflictError(f"run {run.id} is {run.status}: nothing to stop")
    return run


def end_run(db: Session, *, run: Run, cause: str) -> bool:
    """The server ends a run that is not final; False if it was final already.

    Planned or confirmed: ``cancelled``. Claimed, running or ending: ``stopped`` at once with
    every stored sample and its metrics (missing chunks listed), ``server_stop_cause`` =
    ``cause``; the bridge's stop cause, if it reported one, stays the run's. Such a run still
    takes the bridge's late chunks and finish report. The caller holds the run's lock.
    """
    if run.status in TERMINAL:
        return False
    now = utcnow()
    if run.status in ("planned", "confirmed"):
        run.status, run.stop_cause, run.finished_at = "cancelled", cause, now
        db.flush()
        return True
    run.server_stop_cause = cause
    run.stop_cause = run.stop_cause or cause
    run.status, run.finished_at = "stopped", now
    run.ended_at = run.ended_at or now
    _refresh_metrics(db, run)
    db.flush()
    return True


def end_session_runs(db: Session, *, session_id: int, cause: str) -> list[Run]:
    """End every run of a session that is not final (:func:`end_run`); the runs ended."""
    ids = db.scalars(select(Run.id).where(Run.session_id == session_id,
                                          Run.status.not_in(TERMINAL)).order_by(Run.id)).all()
    ended = []
    for run_id in ids:
        run = lock_run(db, run_id=run_id)
        if end_run(db, run=run, cause=cause):
            ended.append(run)
    return ended


def plan_json(run: Run, session: TherapySession | None) -> dict[str, Any]:
    """The plan the bridge executes (docs/device-api.md)."""
    condition = session.patient.condition if session else "healthy"
    gains = None
    if run.kind == "controlled":
        gains = {"alpha1": run.alpha1, "alpha2": run.alpha2, "ks": run.ks, "beta": run.beta}
    return {
        "run_id": run.id, "session_id": run.session_id, "status": run.status,
        "condition": condition, "kind": run.kind, "reference": run.reference,
        "gains": gains, "gains_source": run.gains_source, "pw0_us": run.pw0_us,
        "pw_upper_us": run.pw_upper_us, "duration_s": run.duration_s,
        "current_ma": run.current_ma, "frequency_hz": run.frequency_hz, "ts_s": run.ts_s,
        "tau_s": run.tau_s, "resting_angle_deg": session.resting_angle_deg if session else None,
        "seed": run.seed, "rho_min_us": run.rho_min_us, "rho_max_us": run.rho_max_us,
        "mode": run.mode, "pw_us": run.pw_us, "theta_min_deg": THETA_MIN_DEG,
        "theta_max_deg": STEP_DEG[condition], "max_chunk_samples": store.MAX_CHUNK_SAMPLES,
    }


def claim_next(db: Session, *, device_id: int) -> Run | None:
    """Claim the oldest confirmed run of a device (or give back one it claimed, not started).

    The claim is a conditional UPDATE, so two bridge processes never get the same run.
    """
    again = db.scalar(select(Run).where(Run.device_id == device_id, Run.status == "claimed")
                      .order_by(Run.id).limit(1))
    if again is not None:
        return again
    candidates = db.scalars(select(Run.id).where(Run.device_id == device_id,
                                                 Run.status == "confirmed")
                            .order_by(Run.confirmed_at, Run.id).limit(5)).all()
    for run_id in candidates:
        res = db.execute(update(Run).where(Run.id == run_id, Run.status == "confirmed")
                         .values(status="claimed", claimed_at=utcnow()))
        if res.rowcount == 1:  # type: ignore[attr-defined]
            return get_run(db, run_id=run_id)
    return None


def mark_started(db: Session, *, run: Run) -> Run:
    """The bridge started the run's loop."""
    run = lock_run(db, run_id=run.id)
    if run.status in ("running", "ending", "completed", "stopped"):
        return run  # a repeated report (the bridge retries when an answer is lost)
    if run.status != "claimed":
        raise ConflictError(f"run {run.id} is {run.status}: only a claimed run can start")
    run.status, run.started_at = "running", utcnow()
    run.device_seen_at = run.started_at
    db.flush()
    return run


def ingest_chunk(
    db: Session, *, run: Run, seq: int, columns: Mapping[str, Sequence[float]],
) -> tuple[bool, store.PackedChunk]:
    """Validate and store chunk ``seq`` of a run; returns (stored, chunk).

    ``stored`` is False for an identical duplicate. Raises 409 for different content at an
    existing number or a chunk the run does not take, 422 for invalid content; nothing is
    stored then. The checks against stored chunks are made under the run's lock.
    """
    stored, chunk, _ = ingest_chunk_of(db, run_id=run.id, pw_upper_us=run.pw_upper_us, seq=seq,
                                       columns=columns)
    return stored, chunk


_INSERT_CHUNK = insert(cast(Table, RunChunk.__table__))
_RUN_SCOPE = select(Run.device_id, Run.pw_upper_us).where(Run.id == bindparam("run_id"))
"""What the chunk PUT needs of a run before its lock: built once (its SQL is cached)."""


def device_scope(db: Session, *, run_id: int) -> tuple[int | None, float]:
    """A run's ``(device_id, pw_upper_us)`` (two columns, no ORM object), or 404.

    Enough to authorise a chunk and validate its samples before the run is locked; the
    chunk's other checks are made on the run re-read under its lock (:func:`lock_run`).
    """
    row = db.execute(_RUN_SCOPE, {"run_id": run_id}).first()
    if row is None:
        raise NotFoundError(f"run {run_id} does not exist")
    return row.device_id, row.pw_upper_us


def ingest_chunk_of(
    db: Session, *, run_id: int, pw_upper_us: float, seq: int,
    columns: Mapping[str, Sequence[float]],
) -> tuple[bool, store.PackedChunk, Run]:
    """:func:`ingest_chunk` of the run ``run_id`` (PW bounds ``[0, pw_upper_us]`` us), which is
    read only under its lock; returns (stored, chunk, run as locked and updated).

    The samples are validated before the lock is taken (no lock is held while they are
    checked); ``pw_upper_us`` is a planned bound, not changed once the run is planned.
    """
    if not 0 <= seq < store.MAX_CHUNKS:
        raise InvalidError(f"chunk numbers run from 0 to {store.MAX_CHUNKS - 1}, got {seq}")
    arrays = store.validate_columns(columns, pw_upper_us=pw_upper_us)
    chunk = store.pack(arrays)
    run = lock_run(db, run_id=run_id)
    existing, before, after = _stored_around(db, run.id, seq)
    if existing is not None:  # a blind retry is acknowledged in any state, even after the end
        return _duplicate(run, seq, existing, chunk), chunk, run
    _check_takes_chunk(run, seq)
    if run.columns is not None and run.columns != chunk.columns:
        raise InvalidError(f"columns {chunk.columns} differ from the run's first chunk "
                           f"{run.columns}")
    if chunk.t1_s > run.duration_s + TIME_MARGIN_S:
        raise InvalidError(f"t_s reaches {chunk.t1_s:g} s, beyond the run's planned duration "
                           f"{run.duration_s:g} s")
    _check_time_order(seq, chunk, before, after)
    # a Core INSERT on the session's connection: the unit of work's insert of a new object
    # cost more CPU than the statement (the chunk is not read back in this session)
    db.connection().execute(_INSERT_CHUNK, {
        "run_id": run.id, "seq": seq, "n_samples": chunk.n_samples, "t0_s": chunk.t0_s,
        "t1_s": chunk.t1_s, "data": chunk.data, "digest": chunk.digest, "created_at": utcnow()})
    _count_chunk(db, run, chunk)
    if run.status == "ending":
        maybe_finalize(db, run=run)
    elif run.status == "stopped":  # a late chunk of a run the server ended
        _refresh_metrics(db, run)
    return True, chunk, run


_RUNS = cast(Table, Run.__table__)
_COUNT_CHUNK = (update(_RUNS).where(_RUNS.c.id == bindparam("run_id")).values(
    n_chunks=bindparam("new_n_chunks"), n_samples=bindparam("new_n_samples"),
    columns=bindparam("new_columns", type_=_RUNS.c.columns.type),
    device_seen_at=bindparam("new_device_seen_at", type_=_RUNS.c.device_seen_at.type)))


def _count_chunk(db: Session, run: Run, chunk: store.PackedChunk) -> None:
    """Count a stored chunk in its run (locked by the caller): chunks, samples, the columns of
    a first chunk, the time the device was last heard of.

    One Core UPDATE, and the loaded run set to the values written (as committed, so the session
    does not write them again): the unit of work's flush of the one changed object cost more
    CPU than the statement.
    """
    values = {"n_chunks": run.n_chunks + 1, "n_samples": run.n_samples + chunk.n_samples,
              "columns": run.columns if run.columns is not None else chunk.columns,
              "device_seen_at": utcnow() if run.status in RUN_ON_DEVICE else run.device_seen_at}
    db.connection().execute(_COUNT_CHUNK, {"run_id": run.id,
                                           **{f"new_{k}": v for k, v in values.items()}})
    for name, value in values.items():
        set_committed_value(run, name, value)


def _check_takes_chunk(run: Run, seq: int) -> None:
    reported = run.finish_report["n_chunks"] if run.finish_report is not None else None
    if reported is not None and seq >= reported:
        raise ConflictError(f"run {run.id} was reported finished with {reported} chunks "
                            f"(0 to {reported - 1}); chunk {seq} is beyond")
    if run.status not in RUN_ON_DEVICE and not _server_stopped(run):
        raise ConflictError(f"run {run.id} is {run.status}: chunks are accepted while claimed, "
                            "running or ending, or late after the server stopped the run")


def _server_stopped(run: Run) -> bool:
    """Stopped by the server (device lost, stop unanswered, session abandoned): the bridge's
    journal may still deliver chunks and its report."""
    return run.status == "stopped" and run.server_stop_cause is not None


def _duplicate(run: Run, seq: int, existing: Row[Any], chunk: store.PackedChunk) -> bool:
    if existing.digest != chunk.digest:
        raise ConflictError(f"chunk {seq} of run {run.id} is already stored with different content")
    return False


def _stored_around_statement() -> Any:
    cols = (RunChunk.seq, RunChunk.t0_s, RunChunk.t1_s, RunChunk.digest)
    of_run = RunChunk.run_id == bindparam("run_id")
    seq: BindParameter[int] = bindparam("seq")
    same = select(*cols).where(of_run, RunChunk.seq == seq)
    below = select(*cols).where(of_run, RunChunk.seq < seq).order_by(RunChunk.seq.desc()).limit(1)
    above = select(*cols).where(of_run, RunChunk.seq > seq).order_by(RunChunk.seq).limit(1)
    return union_all(same, select(below.subquery()), select(above.subquery()))


_STORED_AROUND = _stored_around_statement()
"""Built once: building the union per chunk cost more CPU than running it."""


def _stored_around(db: Session, run_id: int, seq: int
                   ) -> tuple[Row[Any] | None, Row[Any] | None, Row[Any] | None]:
    """The stored chunk ``seq`` of a run and its nearest stored neighbours below and above
    (``seq``, ``t0_s``, ``t1_s``, ``digest``; None where there is none), in one query."""
    rows = db.execute(_STORED_AROUND, {"run_id": run_id, "seq": seq}).all()
    by_side = {(row.seq > seq) - (row.seq < seq): row for row in rows}
    return by_side.get(0), by_side.get(-1), by_side.get(1)


def _check_time_order(seq: int, chunk: store.PackedChunk, before: Row[Any] | None,
                      after: Row[Any] | None) -> None:
    """The chunk lies after every stored chunk of a lower number and before every one of a
    higher number: the nearest stored ones on each side (gaps allowed), since the stored
    chunks are in time order already (each was checked so, under the run's lock)."""
    if before is not None and not chunk.t0_s > before.t1_s:
        raise InvalidError(f"chunk {seq} starts at t_s={chunk.t0_s:g}, not after the end of "
                           f"chunk {before.seq} (t_s={before.t1_s:g})")
    if after is not None and not chunk.t1_s < after.t0_s:
        raise InvalidError(f"chunk {seq} ends at t_s={chunk.t1_s:g}, not before the start of "
                           f"chunk {after.seq} (t_s={after.t0_s:g})")


def finish_run(db: Session, *, run: Run, report: dict[str, Any]) -> Run:
    """The bridge's final report; the run finishes once every chunk is stored.

    Made under the run's lock: a chunk stored at the same moment is either counted here or
    finalises the run itself. A repeated identical report finalises a run that can be.
    """
    run = lock_run(db, run_id=run.id)
    if run.finish_report is not None:
        if run.finish_report != report:
            raise ConflictError(f"run {run.id} was already reported finished with a different "
                                "report")
        maybe_finalize(db, run=run)
        return run
    # one read of the stored chunk numbers serves the report's check, the count and the
    # missing list (100 chairs ending together made the repeated reads a CPU burst)
    seqs = stored_seqs(db, run_id=run.id)
    if _server_stopped(run):  # the bridge's late report: kept, the run stays stopped
        _check_report(run, report, seqs)
        run.finish_report, run.stop_t_s = report, report.get("stop_t_s")
        run.timing, run.rho_result = report.get("timing"), report.get("rho_result")
        _refresh_metrics(db, run, seqs)
        db.flush()
        return run
    if run.status not in ("claimed", "running"):
        raise ConflictError(f"run {run.id} is {run.status}: only a claimed or running run can "
                            "finish")
    _check_report(run, report, seqs)
    run.finish_report = report
    run.stop_cause = report.get("stop_cause")
    run.stop_t_s = report.get("stop_t_s")
    run.timing = report.get("timing")
    run.rho_result = report.get("rho_result")
    run.status, run.ended_at = "ending", utcnow()
    run.device_seen_at = run.ended_at
    if not maybe_finalize(db, run=run, seqs=seqs):
        db.flush()
    return run


def _check_report(run: Run, report: dict[str, Any], seqs: Sequence[int]) -> None:
    if report["status"] == "stopped" and not report.get("stop_cause"):
        raise InvalidError("a stopped run needs its stop_cause")
    if report["status"] == "completed" and report.get("stop_cause"):
        raise InvalidError("a completed run has no stop_cause (report status 'stopped')")
    if run.kind != "rho_test" and report.get("rho_result") is not None:
        raise InvalidError("rho_result belongs to rho tests only")
    last = max(seqs, default=None)
    if last is not None and last >= report["n_chunks"]:
        raise ConflictError(f"chunk {last} of run {run.id} is stored but the report says "
                            f"{report['n_chunks']} chunks (0 to {report['n_chunks'] - 1})")
    if run.n_samples > report["n_samples"]:
        raise InvalidError(f"the report says {report['n_samples']} samples but {run.n_samples} "
                           "are stored already")


def stored_seqs(db: Session, *, run_id: int) -> list[int]:
    """The numbers of a run's stored chunks, in no particular order."""
    return list(db.scalars(select(RunChunk.seq).where(RunChunk.run_id == run_id)))


def _missing(report: Mapping[str, Any], seqs: Sequence[int]) -> list[int]:
    have = set(seqs)
    return [s for s in range(int(report["n_chunks"])) if s not in have]


def missing_chunks(db: Session, *, run: Run) -> list[int]:
    """Chunk numbers below the reported count that are not stored yet.

    A final run answers from its metrics: they were computed, under the run's lock, from the
    chunks stored when it became final and again after every late chunk it took.
    """
    if run.finish_report is None:
        return []
    if run.status in RUN_TERMINAL and run.metrics is not None:
        return list(run.metrics.get("missing_chunks", []))
    return _missing(run.finish_report, stored_seqs(db, run_id=run.id))


def maybe_finalize(db: Session, *, run: Run, seqs: Sequence[int] | None = None) -> bool:
    """Finish an ``ending`` run whose chunks are all stored: metrics, final status.

    The caller holds the run's lock (:func:`lock_run`); ``seqs``, the stored chunk numbers,
    if it has read them under that lock.
    """
    report = run.finish_report
    if run.status != "ending" or report is None:
        return False
    seqs = stored_seqs(db, run_id=run.id) if seqs is None else seqs
    if len(seqs) != report["n_chunks"]:
        return False
    _refresh_metrics(db, run, seqs)
    run.status, run.finished_at = report["status"], utcnow()
    db.flush()
    return True


def _refresh_metrics(db: Session, run: Run, seqs: Sequence[int] | None = None) -> None:
    """(Re)compute a run's metrics from every stored sample; say what is missing (``seqs``: the
    stored chunk numbers, if the caller read them under the run's lock)."""
    metrics = compute_metrics(db, run=run)
    report = run.finish_report
    if report is not None:
        missing = _missing(report, stored_seqs(db, run_id=run.id) if seqs is None else seqs)
        if missing:
            metrics["missing_chunks"] = missing
        elif run.n_samples != report["n_samples"]:
            # the chunks are complete but the sample count disagrees: keep the data, say so
            metrics["warning"] = (f"report said {report['n_samples']} samples, "
                                  f"{run.n_samples} stored")
    run.metrics = metrics


def compute_metrics(db: Session, *, run: Run) -> dict[str, Any]:
    """Metrics of a run's recording: SPEC section 6 for controlled runs."""
    if not run.columns or run.n_samples == 0:
        return {"n_samples": 0}
    with db.no_autoflush:  # the chunk rows read do not depend on the run's pending changes
        cols = store.load_columns(db, run_id=run.id, columns=run.columns, layout=run.columns)
    out: dict[str, Any] = {"n_samples": int(cols["t_s"].size)}
    if run.kind in ("controlled", "imported") and run.reference in ("sine", "step"):
        out.update(run_metrics(run.reference, cols["t_s"], cols["ref_deg"],
                               cols["angle_deg"]).to_dict())
    else:
        out["duration_s"] = float(cols["t_s"][-1] - cols["t_s"][0])
    if cols["t_s"].size > 1:
        out["pearson_pw_angle"] = pearson_corr(cols["pw_us"], cols["angle_deg"])
    return out


_STOP_STATE = select(Run.id, Run.status, Run.stop_requested_at, Run.stop_request_cause,
                     Run.stop_cause, Run.finished_at)


def stop_commands(db: Session, *, run_ids: Sequence[int]) -> dict[int, dict[str, Any]]:
    """:func:`stop_command` of many runs in one query (the waiting long polls of a process);
    a run that does not exist is left out."""
    rows = db.execute(_STOP_STATE.where(Run.id.in_(run_ids))).all()
    return {row.id: stop_command(cast(Row[Any], row)) for row in rows}


def stop_command(run: Run | Row[Any]) -> dict[str, Any]:
    """What the commands long poll answers (of a run, or a row of :data:`_STOP_STATE`)."""
    if run.stop_requested_at is not None:
        return {"stop": True, "cause": run.stop_request_cause,
                "requested_at": run.stop_requested_at}
    if run.status in TERMINAL:
        return {"stop": True, "cause": run.stop_cause or "run_over",
                "requested_at": run.finished_at}
    return {"stop": False, "cause": None, "requested_at": None}


def training_runs(db: Session, *, patient_id: int) -> list[Run]:
    """The patient's training data (SPEC s. 2): identification runs and tuned-gain runs.

    A run marked for missed ticks (:func:`backend.services.run_text.timing_flag`) stays in:
    its samples record the PW the stimulator held, so the model learns what happened."""
    return list(db.scalars(select(Run).where(
        Run.patient_id == patient_id, Run.role.in_(("identification", "tuned")),
        Run.status.in_(RUN_FINISHED), Run.n_samples > 0,
        Run.voided_at.is_(None)).order_by(Run.id)))


def void_run(db: Session, *, run: Run, user_id: int, reason: str) -> Run:
    """Void a finished run (recorded or imported): it stays, with who and why, but no longer
    feeds training or the history tables; 409 if it is not finished or already void."""
    if run.voided_at is not None:
        raise ConflictError(f"run {run.id} was voided at {run.voided_at.isoformat()}")
    if run.status not in RUN_FINISHED:
        raise ConflictError(f"run {run.id} is {run.status}: only a finished run can be voided")
    run.voided_at, run.voided_by_id, run.void_reason = utcnow(), user_id, reason
    db.flush()
    return run


def read_samples(db: Session, *, run: Run, max_points: int | None) -> dict[str, Any]:
    """Columnar samples of a run for plotting (decimated to ``max_points``)."""
    cols = store.load_columns(db, run_id=run.id, columns=run.columns or store.REQUIRED_COLUMNS)
    n = int(cols["t_s"].size)
    dec = store.decimate(cols, max_points)
    return {"run_id": run.id, "n_samples": n, "n_points": int(dec["t_s"].size),
            "columns": store.columnar_json(dec)}

