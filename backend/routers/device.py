"""The device API (docs/device-api.md): claim, plan, chunks, finish, commands."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Iterator
from typing import Annotated, Any

from fastapi import APIRouter, BackgroundTasks, Path, Query, Request, Response
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from backend import audit
from backend import metrics as prom
from backend.admission import release_slot
from backend.auth import DevicePrincipal
from backend.dbdeps import DbSession
from backend.deps import DeviceRunCall, DeviceRunCallDep, DeviceRunDep, audit_access
from backend.errors import ThrottledError
from backend.live import status_event
from backend.models import Run, TherapySession, utcnow
from backend.notify import device_topic, run_topic
from backend.schemas import (
    ChunkIn,
    ChunkOut,
    CommandOut,
    FinishIn,
    FinishOut,
    HeartbeatIn,
    HeartbeatOut,
    Message,
    PlanOut,
    StartedIn,
)
from backend.services import flows, run_leases, runs
from backend.services import recording_store as store
from backend.states import RUN_ON_DEVICE

router = APIRouter(prefix="/api/v1/device", tags=["device"])
SAFETY_CHECK_S = 1.0
"""A waiting long poll re-reads the database this often even without a notification."""
MAX_POLLS_PER_DEVICE = 4
"""Long polls (runs/next and commands together) one device may hold open in one process."""
MAX_WAIT_S = 30.0
ERRORS: dict[int | str, dict[str, Any]] = {409: {"model": Message}, 422: {"model": Message}}
WaitS = Annotated[float, Query(ge=0, le=MAX_WAIT_S, allow_inf_nan=False)]


def _plan(db: DbSession, run: Run) -> PlanOut:
    session = db.get(TherapySession, run.session_id) if run.session_id else None
    return PlanOut(**runs.plan_json(run, session))


@router.post("/heartbeat", response_model=HeartbeatOut)
def heartbeat(body: HeartbeatIn, principal: DevicePrincipal, db: DbSession) -> HeartbeatOut:
    """The bridge is alive; answers how many confirmed runs wait for it."""
    device = principal.device
    assert device is not None
    device.last_seen_at, device.last_state = utcnow(), body.model_dump()
    run = db.get(Run, body.run_id) if body.run_id is not None else None
    if run is not None and run.device_id == device.id:
        run_leases.renew_lease(db, run=run)
    waiting = db.scalar(select(func.count()).select_from(Run).where(
        Run.device_id == device.id, Run.status == "confirmed")) or 0
    return HeartbeatOut(device_id=device.id, server_time=utcnow(), confirmed_runs=waiting)


def _claim(request: Request, device_id: int, actor: audit.Actor) -> PlanOut | None:
    with request.app.state.sessionmaker() as db:
        run = runs.claim_next(db, device_id=device_id)
        if run is None:
            db.rollback()
            return None
        plan = _plan(db, run)
        audit.record(db, actor=actor, action="read", resource="plan", resource_id=run.id,
                     patient_id=run.patient_id, detail={"step": "claim"})
        db.commit()
        return plan


@contextlib.contextmanager
def _poll_slot(request: Request, device_id: int, kind: str) -> Iterator[None]:
    """One of the device's long polls in this process; 429 beyond MAX_POLLS_PER_DEVICE."""
    polls: dict[int, int] = request.app.state.open_polls  # touched by the event loop only
    n = polls.get(device_id, 0)
    if n >= MAX_POLLS_PER_DEVICE:
        raise ThrottledError(f"device {device_id} has {n} long polls open on this server, the "
                             f"most allowed: keep one runs/next poll, or one commands poll per "
                             "running run, and re-issue it when it answers")
    polls[device_id] = n + 1
    prom.LONG_POLLS.labels(kind).inc()
    try:
        yield
    finally:
        prom.LONG_POLLS.labels(kind).dec()
        polls[device_id] -= 1
        if not polls[device_id]:
            del polls[device_id]


async def _sleep_until(woke: asyncio.Event, timeout_s: float) -> None:
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(woke.wait(), timeout_s)


@router.get("/runs/next", response_model=PlanOut, responses={204: {"description": "no run"}})
async def next_run(principal: DevicePrincipal, db: DbSession, request: Request,
                   wait_s: WaitS = 0.0) -> Any:
    """Long poll: claim the oldest confirmed run of this device (200 plan), else 204.

    Wakes when a run is confirmed for this device (a notification), else every
    SAFETY_CHECK_S."""
    assert principal.device is not None
    device_id, actor = principal.device.id, principal.actor()
    await run_in_threadpool(db.close)  # hold no connection while waiting
    release_slot(request)  # nor one of the process's request slots
    deadline = time.monotonic() + wait_s
    with _poll_slot(request, device_id, "next"):
        async with request.app.state.notifier.listen(device_topic(device_id)) as woke:
            while True:
                woke.clear()  # before the read: a notification during it wakes the next wait
                plan = await request.app.state.poll_reads.run(_claim, request, device_id,
                                                              actor)
                if plan is not None:
                    return plan
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return Response(status_code=204)
                await _sleep_until(woke, min(remaining, SAFETY_CHECK_S))


@router.get("/runs/{run_id}", response_model=PlanOut)
def get_plan(run: DeviceRunDep, principal: DevicePrincipal, db: DbSession) -> PlanOut:
    """The plan of one of this device's runs."""
    audit_access(db, principal, "read", "plan", run.id, run.patient_id)
    return _plan(db, run)


@router.post("/runs/{run_id}/started", response_model=PlanOut, responses=ERRORS)
def started(body: StartedIn, run: DeviceRunDep, principal: DevicePrincipal, db: DbSession,
            request: Request, background: BackgroundTasks) -> PlanOut:
    """The bridge started the run's real-time loop."""
    run = runs.mark_started(db, run=run)
    audit_access(db, principal, "update", "run", run.id, run.patient_id, step="started")
    background.add_task(request.app.state.live.publish, run.id, status_event(run))
    return _plan(db, run)


@router.put("/runs/{run_id}/chunks/{seq}", response_model=ChunkOut, status_code=201,
            responses={200: {"model": ChunkOut, "description": "identical duplicate"},
                       413: {"model": Message}, **ERRORS})
async def put_chunk(body: ChunkIn, call: DeviceRunCallDep, db: DbSession, request: Request,
                    response: Response, background: BackgroundTasks,
                    seq: Annotated[int, Path(ge=0, lt=store.MAX_CHUNKS)]) -> ChunkOut:
    """Store chunk ``seq`` (201), or acknowledge an identical retry (200).

    Two thread hops in all (the caller and run, then this): the store and the commit run in
    one, so the session's end has nothing left to do in a thread of its own.
    """
    columns: dict[str, list[float]] = {"t_s": body.t_s, "ref_deg": body.ref_deg,
                                       "angle_deg": body.angle_deg, "pw_us": body.pw_us,
                                       **body.extra}
    stored, chunk, run = await run_in_threadpool(_store_chunk, db, call, seq, columns)
    if not stored:
        response.status_code = 200
    else:
        background.add_task(request.app.state.live.publish, run.id,
                            {"type": "chunk", "seq": seq, **columns})
        if run.status in runs.TERMINAL:
            background.add_task(request.app.state.live.publish, run.id, status_event(run))
    return ChunkOut(run_id=run.id, seq=seq, n_samples=chunk.n_samples, stored=stored)


def _store_chunk(db: DbSession, call: DeviceRunCall, seq: int,
                 columns: dict[str, list[float]]) -> tuple[bool, store.PackedChunk, Run]:
    """Ingest, audit and commit one chunk (in the thread pool); the run as committed."""
    with prom.CHUNK_SECONDS.time():
        stored, chunk, run = runs.ingest_chunk_of(db, run_id=call.run_id,
                                                  pw_upper_us=call.pw_upper_us, seq=seq,
                                                  columns=columns)
    if stored:
        prom.SAMPLES_INGESTED.inc(chunk.n_samples)
    flows.run_finalized(db, run=run)
    if stored and _audits_stream(run):
        audit_access(db, call.principal, "create", "samples", run.id, run.patient_id, seq=seq,
                     n=chunk.n_samples, n_chunks=run.n_chunks)
    db.commit()  # before the answer, as the session's end would (objects stay loaded)
    return stored, chunk, run


def _audits_stream(run: Run) -> bool:
    """Whether the chunk just stored opens or closes its run's sample stream: the first stored
    chunk, and any chunk stored once the run is off the device (the one that completes it, a
    late one after the server stopped it). One entry per chunk (two a second per chair) took
    the audit chain's lock on every upload, which serialised all devices' uploads; each chunk
    row keeps its own time and digest, and the finish report is audited too."""
    return run.n_chunks == 1 or run.status not in RUN_ON_DEVICE


@router.post("/runs/{run_id}/finish", response_model=FinishOut, responses=ERRORS)
def finish(body: FinishIn, run: DeviceRunDep, principal: DevicePrincipal, db: DbSession,
           request: Request, background: BackgroundTasks) -> FinishOut:
    """The bridge's final report; the run finishes once all its chunks are stored."""
    first_report = run.finish_report is None
    run = runs.finish_run(db, run=run, report=body.model_dump(mode="json"))
    flows.run_finalized(db, run=run)
    if first_report and body.timing is not None:
        prom.MISSED_DEADLINES.inc(body.timing.missed_deadlines)
    audit_access(db, principal, "update", "run", run.id, run.patient_id, step="finish",
                 status=body.status)
    background.add_task(request.app.state.live.publish, run.id, status_event(run))
    return FinishOut(run_id=run.id, status=run.status,
                     missing_chunks=runs.missing_chunks(db, run=run))


def _renew_and_close(db: DbSession, run: Run) -> None:
    # the poll renews the run's lease, then holds no connection while it waits
    run_leases.renew_lease(db, run=run)
    db.commit()
    db.close()


def read_stop_commands(sessionmaker: Callable[[], Session],
                       run_ids: list[int]) -> dict[int, dict[str, Any]]:
    """What the commands polls of ``run_ids`` answer now, in one query (``app.state.stop_reads``
    batches the waiting polls' reads)."""
    with sessionmaker() as db:
        return runs.stop_commands(db, run_ids=run_ids)


def _until_safety_check_s() -> float:
    """Time to the process's next safety check (s): every waiting poll wakes at the same
    instants, so that their re-reads go to the database as one query."""
    return SAFETY_CHECK_S - time.monotonic() % SAFETY_CHECK_S


@router.get("/runs/{run_id}/commands", response_model=CommandOut,
            responses={429: {"model": Message}})
async def commands(run: DeviceRunDep, principal: DevicePrincipal, db: DbSession,
                   request: Request, wait_s: WaitS = 0.0) -> CommandOut:
    """Long poll: answers as soon as a stop is requested or the run ends (woken by the run's
    notification, with a database check every SAFETY_CHECK_S in case one was lost)."""
    assert principal.device is not None
    run_id, device_id = run.id, principal.device.id
    with _poll_slot(request, device_id, "commands"):
        await run_in_threadpool(_renew_and_close, db, run)
        release_slot(request)  # a waiting poll holds no connection and no request slot
        deadline = time.monotonic() + wait_s
        async with request.app.state.notifier.listen(run_topic(run_id)) as woke:
            while True:
                woke.clear()  # before the read: a notification during it wakes the next wait
                command = await request.app.state.stop_reads.read(run_id)
                remaining = deadline - time.monotonic()
                if command["stop"] or remaining <= 0:
                    if command["stop"]:  # the page learns at once that the device has the stop
                        # in a thread: a Redis publish is a blocking round trip (up to its 2 s
                        # timeout), which on the event loop held every other request
                        await run_in_threadpool(request.app.state.live.publish, run_id, {
                            "type": "stop_delivered", "stop_cause": command["cause"]})
                    return CommandOut(**command)
                await _sleep_until(woke, min(remaining, _until_safety_check_s()))
