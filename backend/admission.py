"""Load shedding: how many requests one API process handles at once, and 503 beyond.

Every request except static files and ``/healthz`` takes one of ``NMES_MAX_REQUESTS`` slots
of its process before it runs (a pure ASGI middleware, :class:`LoadShedding`). A request that
finds none free waits in line (first come, first served) up to ``NMES_REQUEST_QUEUE_S``; then,
or at once when the line is ``NMES_REQUEST_LINE`` long, it is answered ``503`` with
``Retry-After`` and nothing is changed: the device API's calls are idempotent and the bridge
retries a 503. A chair's heartbeat and commands long poll (:func:`is_liveness`) go to the head
of the line: when a process suddenly carries another one's chairs (that one died), their
uploads wait, journaled, while the chairs keep the contact their 3 s link rule asks for and a
stop still reaches them.
A slot is given back when the answer starts (a live stream gives it back when its first
bytes go out) or when a long poll starts to wait (:func:`release_slot`): a waiting poll holds
neither a slot nor a database connection. The long polls' database reads while they wait
share ``POLL_READ_SLOTS`` slots of their own (:class:`PollReads`); their periodic re-reads of
the same kind, made at the same instants, go to the database as one (:class:`BatchedReads`).

The database pool is sized from these numbers (``backend.settings.Settings.db_pool_size``):
every admitted request can have its connection at once, so a request never waits for the pool
and the server never answers 500 for want of a connection.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import weakref
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any, Generic, TypeVar

from starlette.concurrency import run_in_threadpool
from starlette.requests import Request

from backend import metrics as prom
from backend.settings import POLL_READ_SLOTS

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]
T = TypeVar("T")
V = TypeVar("V")

RETRY_AFTER_S = 1
"""The ``Retry-After`` of a shed request (s): about the time a line of requests takes."""
EXEMPT_PREFIXES = ("/healthz", "/static/", "/vendor/", "/favicon")
"""Paths that touch no database and are never shed."""
_RELEASE = "nmes_release_slot"


class Admission:
    """``max_requests`` slots, a first-come-first-served line of at most ``max_line`` waiters.

    Used from the event loop only (not thread-safe, needs no lock).

    Parameters
    ----------
    max_requests : requests handled at once.
    queue_s : the longest wait in line for a slot (s); 0: no line, shed at once.
    max_line : the longest line (default: as many as the slots).
    """

    def __init__(self, max_requests: int, queue_s: float, max_line: int | None = None) -> None:
        self.max_requests = max_requests
        self.queue_s = queue_s
        self.max_line = max_requests if max_line is None else max_line
        self.in_flight = 0
        self._line: collections.deque[asyncio.Future[None]] = collections.deque()

    @property
    def waiting(self) -> int:
        """Requests in line now."""
        return sum(not f.done() for f in self._line)

    async def acquire(self, first: bool = False) -> bool:
        """Take a slot (True), or give up (False) after ``queue_s`` or on a full line.

        ``first``: a liveness request (:func:`is_liveness`) goes to the head of the line,
        full or not: it is small, and what a chair's safety rules wait for.
        """
        if self.in_flight < self.max_requests and (first or not self.waiting):
            self.in_flight += 1
            return True
        if self.queue_s <= 0 or (self.waiting >= self.max_line and not first):
            return False
        slot: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        if first:
            self._line.appendleft(slot)
        else:
            self._line.append(slot)
        try:
            await asyncio.wait({slot}, timeout=self.queue_s)
        except asyncio.CancelledError:
            self._give_up(slot)
            raise
        if slot.done() and not slot.cancelled():
            return True  # handed over by release(): in_flight already counts it
        self._give_up(slot)
        return False

    def _give_up(self, slot: asyncio.Future[None]) -> None:
        if slot.done() and not slot.cancelled():
            self.release()  # handed over just as the wait ended: pass it on
            return
        slot.cancel()
        with contextlib.suppress(ValueError):
            self._line.remove(slot)

    def release(self) -> None:
        """Give a slot back: to the first waiter in line, else to the pool of free slots."""
        while self._line:
            slot = self._line.popleft()
            if not slot.done():
                slot.set_result(None)
                return
        self.in_flight -= 1


LIVENESS_PATHS = ("/api/v1/device/heartbeat",)
LIVENESS_SUFFIX = "/commands"
"""A device's heartbeat and its commands long poll (``/api/v1/device/runs/{id}/commands``)."""


def is_liveness(path: str) -> bool:
    """Whether ``path`` is one a chair's link rule and stop path need answered first: its
    heartbeat and its commands long poll (a stop reaches the chair through it). They go to
    the head of the line; chunk uploads, journaled on the chair, wait their turn."""
    return path in LIVENESS_PATHS or (path.startswith("/api/v1/device/runs/")
                                      and path.endswith(LIVENESS_SUFFIX))


def busy_body(max_requests: int) -> bytes:
    """The JSON of a shed request's 503."""
    return json.dumps({"detail": f"the server is busy (all {max_requests} request slots of "
                                 "this process in use): nothing was changed, retry after "
                                 f"{RETRY_AFTER_S} s",
                       "retry_after_s": RETRY_AFTER_S}).encode()


async def send_busy(send: Send, body: bytes) -> None:
    """Answer 503 with ``Retry-After`` (pure ASGI)."""
    await send({"type": "http.response.start", "status": 503, "headers": [
        (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
        (b"retry-after", str(RETRY_AFTER_S).encode())]})
    await send({"type": "http.response.body", "body": body})


class LoadShedding:
    """The ASGI middleware of :class:`Admission` (see the module docstring)."""

    def __init__(self, app: ASGIApp, admission: Admission) -> None:
        self.app = app
        self.admission = admission

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"].startswith(EXEMPT_PREFIXES):
            await self.app(scope, receive, send)
            return
        if not await self.admission.acquire(first=is_liveness(scope["path"])):
            prom.REQUESTS_SHED.inc()
            await send_busy(send, busy_body(self.admission.max_requests))
            return
        held = True

        def release() -> None:
            nonlocal held
            if held:
                held = False
                self.admission.release()

        scope.setdefault("state", {})[_RELEASE] = release

        async def send_and_release(message: Message) -> None:
            if message["type"] == "http.response.start":
                release()
            await send(message)

        try:
            await self.app(scope, receive, send_and_release)
        finally:
            release()


def release_slot(request: Request) -> None:
    """Give this request's slot back now (a long poll about to wait; idempotent)."""
    release = request.scope.get("state", {}).get(_RELEASE)
    if callable(release):
        release()


class PollReads:
    """At most :data:`POLL_READ_SLOTS` database reads of waiting long polls at once."""

    def __init__(self, slots: int = POLL_READ_SLOTS) -> None:
        self._slots = asyncio.Semaphore(slots)

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` in the thread pool, once a slot is free."""
        async with self._slots:
            return await run_in_threadpool(fn, *args)


BATCH_WINDOW_S = 0.005
"""How long a batch waits for more reads after its first (s): polls woken by the same timer
tick resume a few event-loop turns apart."""


class BatchedReads(Generic[V]):
    """Reads of one kind by key (e.g. a run's stop state), gathered for :data:`BATCH_WINDOW_S`
    and made as one call of ``read_many(keys)`` in a :class:`PollReads` slot.

    The long polls of a process re-read their runs at the same instants (the safety check):
    one query a second for all of them instead of one per poll, which at 100 devices cost as
    much as their chunk uploads. Used from the event loop only.

    Parameters
    ----------
    read_many : the values of the keys that exist (run in the thread pool).
    poll_reads : the slots the batch's read takes.
    missing : the exception a read of a key that ``read_many`` left out raises.
    """

    def __init__(self, read_many: Callable[[list[int]], dict[int, V]], poll_reads: PollReads,
                 missing: Callable[[int], Exception]) -> None:
        self._read_many, self._poll_reads, self._missing = read_many, poll_reads, missing
        # per event loop: a server has one, but a test client may run a loop per request
        self._waiting: weakref.WeakKeyDictionary[
            asyncio.AbstractEventLoop, dict[int, list[asyncio.Future[V]]]] = (
                weakref.WeakKeyDictionary())
        self._tasks: set[asyncio.Task[None]] = set()
        self.batches = 0
        """Batches read so far (for tests and metrics)."""

    async def read(self, key: int) -> V:
        """The value of ``key``, read in the next batch."""
        loop = asyncio.get_running_loop()
        answer: asyncio.Future[V] = loop.create_future()
        waiting = self._waiting.get(loop)
        if waiting is None:  # the first read of a batch starts it
            waiting = self._waiting[loop] = {}
            task = loop.create_task(self._read_batch(loop))
            self._tasks.add(task)  # held until done: the loop keeps only a weak reference
            task.add_done_callback(self._tasks.discard)
        waiting.setdefault(key, []).append(answer)
        return await answer

    async def _read_batch(self, loop: asyncio.AbstractEventLoop) -> None:
        await asyncio.sleep(BATCH_WINDOW_S)
        batch = self._waiting.pop(loop)
        self.batches += 1
        try:
            found = await self._poll_reads.run(self._read_many, list(batch))
        except Exception as exc:  # every reader gets the error, as a read of its own would
            for answers in batch.values():
                for answer in answers:
                    if not answer.done():
                        answer.set_exception(exc)
            return
        for key, answers in batch.items():
            for answer in answers:
                if answer.done():  # its poll was cancelled (the client went away)
                    continue
                if key in found:
                    answer.set_result(found[key])
                else:
                    answer.set_exception(self._missing(key))
