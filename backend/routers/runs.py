"""Runs as the clinician sees them: confirm, stop, samples, metrics, live stream."""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, BackgroundTasks, Query, Request, Response
from fastapi.responses import StreamingResponse

from backend.auth import AdminPrincipal, UserPrincipal
from backend.dbdeps import DbSession
from backend.deps import RunDep, audit_access
from backend.live import sse, status_event
from backend.models import Run
from backend.notify import device_topic
from backend.schemas import FeedbackIn, Message, MetricsOut, RunOut, SamplesOut, VoidIn
from backend.services import feedback, flows, runs
from backend.services import recording_store as store
from nmes.recordings import to_csv

router = APIRouter(prefix="/api/v1/runs", tags=["runs"])
LIVE_POLL_S = 10.0
"""Keep-alive period of the live stream, and a safety re-read of the run's status (every
status change arrives as an event: this only covers a lost one)."""
LIVE_MAX_S = 3600.0


def publish_status(request: Request, run_id: int, event: dict[str, Any]) -> None:
    """Tell live subscribers the run's status changed (``backend.live.status_event``)."""
    request.app.state.live.publish(run_id, event)


@router.get("/{run_id}", response_model=RunOut)
def get_run(run: RunDep, principal: UserPrincipal, db: DbSession) -> Run:
    """One run."""
    audit_access(db, principal, "read", "run", run.id, run.patient_id)
    return run


@router.post("/{run_id}/confirm", response_model=RunOut, responses={409: {"model": Message}})
def confirm(run: RunDep, principal: UserPrincipal, db: DbSession, request: Request,
            background: BackgroundTasks) -> Run:
    """The clinician confirms a planned run: the device may now claim it (its runs/next poll
    is woken once the confirmation is committed)."""
    assert principal.user is not None
    run = runs.confirm_run(db, run=run, user_id=principal.user.id)
    audit_access(db, principal, "update", "run", run.id, run.patient_id, step="confirm")
    if run.device_id is not None:
        background.add_task(request.app.state.notifier.notify, device_topic(run.device_id))
    return run


@router.post("/{run_id}/void", response_model=RunOut, responses={409: {"model": Message}})
def void(body: VoidIn, run: RunDep, principal: AdminPrincipal, db: DbSession) -> Run:
    """An admin voids a finished run: kept and audited, out of training and the tables."""
    assert principal.user is not None
    run = runs.void_run(db, run=run, user_id=principal.user.id, reason=body.reason)
    audit_access(db, principal, "void", "run", run.id, run.patient_id, reason=body.reason,
                 kind=run.kind, source=run.source_name)
    return run


@router.post("/{run_id}/stop", response_model=RunOut, responses={409: {"model": Message}})
def stop(run: RunDep, principal: UserPrincipal, db: DbSession, request: Request,
         background: BackgroundTasks) -> Run:
    """Stop a run: the bridge's open commands long poll is woken and answers at once."""
    run = runs.request_stop(db, run=run)
    flows.run_finalized(db, run=run)
    audit_access(db, principal, "update", "run", run.id, run.patient_id, step="stop")
    background.add_task(publish_status, request, run.id, status_event(run))
    return run


@router.patch("/{run_id}/feedback", response_model=RunOut, responses={409: {"model": Message}})
def run_feedback(body: FeedbackIn, run: RunDep, principal: UserPrincipal, db: DbSession) -> Run:
    """The patient's comfort rating (0-10) and the clinician's notes of an ended run."""
    feedback.rate_run(run, comfort_0_10=body.comfort_0_10,
                      clinician_notes=body.clinician_notes)
    audit_access(db, principal, "update", "run", run.id, run.patient_id, step="feedback")
    db.flush()
    return run


@router.get("/{run_id}/samples", response_model=SamplesOut)
def samples(run: RunDep, principal: UserPrincipal, db: DbSession,
            max_points: Annotated[int | None, Query(ge=2, le=1_000_000)] = None) -> Response:
    """The run's samples by column, optionally decimated to ``max_points`` for plotting."""
    body = runs.read_samples(db, run=run, max_points=max_points)
    audit_access(db, principal, "read", "samples", run.id, run.patient_id)
    # json.dumps of plain lists is several times faster than FastAPI's encoder for 50k floats
    return Response(content=json.dumps(body, separators=(",", ":")),
                    media_type="application/json")


@router.get("/{run_id}/samples.csv", response_class=Response,
            responses={200: {"content": {"text/csv": {}}}})
def samples_csv(run: RunDep, principal: UserPrincipal, db: DbSession) -> Response:
    """The run's recording in the interchange format (SPEC section 9)."""
    cols = store.load_columns(db, run_id=run.id, columns=run.columns or store.REQUIRED_COLUMNS)
    audit_access(db, principal, "export", "samples", run.id, run.patient_id)
    text = to_csv(store.to_recording(cols)) if cols["t_s"].size else \
        ",".join(run.columns or store.REQUIRED_COLUMNS) + "\n"
    return Response(content=text, media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="run-{run.id}.csv"'})


@router.get("/{run_id}/metrics", response_model=MetricsOut)
def metrics(run: RunDep, principal: UserPrincipal, db: DbSession) -> MetricsOut:
    """Metrics of the run (SPEC section 6), once it is finished."""
    audit_access(db, principal, "read", "metrics", run.id, run.patient_id)
    return MetricsOut(run_id=run.id, status=run.status, metrics=run.metrics)


def _run_status(request: Request, run_id: int) -> dict[str, Any]:
    with request.app.state.sessionmaker() as db:
        return status_event(runs.get_run(db, run_id=run_id))


@router.get("/{run_id}/live", response_class=StreamingResponse,
            responses={200: {"content": {"text/event-stream": {}}}})
def live(run: RunDep, principal: UserPrincipal, db: DbSession,
         request: Request) -> StreamingResponse:
    """Server-sent events of a run: ``status`` and ``chunk`` (columnar samples) events.

    The stream ends with the run (completed, stopped, cancelled).
    """
    audit_access(db, principal, "read", "live", run.id, run.patient_id)
    hub, run_id, first = request.app.state.live, run.id, status_event(run)

    async def events() -> AsyncIterator[str]:
        if first["status"] in runs.TERMINAL:
            yield sse("status", first)
            return
        queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        ready = asyncio.Event()

        async def pump() -> None:
            async for event in hub.subscribe(run_id, ready):
                await queue.put(event)

        # the subscription runs in its own task: timing out a queue read is safe, timing
        # out the generator itself would close it
        task = asyncio.create_task(pump())
        waited = 0.0
        try:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(ready.wait(), LIVE_POLL_S)
            yield sse("status", first)
            while waited < LIVE_MAX_S:
                try:
                    event = await asyncio.wait_for(queue.get(), LIVE_POLL_S)
                except TimeoutError:
                    waited += LIVE_POLL_S
                    now = await request.app.state.poll_reads.run(_run_status, request, run_id)
                    if now["status"] in runs.TERMINAL:
                        yield sse("status", now)
                        return
                    yield ": keep-alive\n\n"
                    continue
                yield sse(event["type"], event)
                if event["type"] == "status" and event["status"] in runs.TERMINAL:
                    return
        finally:
            task.cancel()
            with contextlib.suppress(BaseException):
                await task

    return StreamingResponse(events(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
