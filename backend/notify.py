"""Wake-ups of long polls: events, not polling.

A long poll (the bridge's ``commands`` and ``runs/next``) listens on a topic (``run:<id>``,
``device:<id>``), reads the database once, and then sleeps until the topic is notified (or a
slow safety interval passes, in case a notification was lost). Publishers notify after their
transaction committed. With ``REDIS_URL`` notifications go through Redis pub/sub (channels
``nmes:notify:<topic>``; one pattern subscription per API process, so any process wakes the
polls of every other); otherwise they stay in process memory (the embedded default, one
process). A notification carries nothing: the woken poll reads the state from the database.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import AsyncIterator
from typing import Any, Protocol

from backend.live import LiveHub

log = logging.getLogger(__name__)
PREFIX = "nmes:notify:"


class Notifier(Protocol):
    """Topic wake-ups across the API processes."""

    def notify(self, topic: str) -> None:
        """Wake every listener of ``topic`` (any thread; never raises)."""

    def listen(self, topic: str) -> contextlib.AbstractAsyncContextManager[asyncio.Event]:
        """An event set whenever ``topic`` is notified while the context is open."""

    def close(self) -> None:
        """Release connections and threads."""


class Waiters:
    """The listeners of this process, by topic (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by_topic: dict[str, set[tuple[asyncio.AbstractEventLoop, asyncio.Event]]] = {}

    @contextlib.asynccontextmanager
    async def listen(self, topic: str) -> AsyncIterator[asyncio.Event]:
        """Register an event for ``topic`` for the duration of the context."""
        entry = (asyncio.get_running_loop(), asyncio.Event())
        with self._lock:
            self._by_topic.setdefault(topic, set()).add(entry)
        try:
            yield entry[1]
        finally:
            with self._lock:
                subs = self._by_topic.get(topic)
                if subs is not None:
                    subs.discard(entry)
                    if not subs:
                        del self._by_topic[topic]

    def wake(self, topic: str) -> None:
        """Set the event of every listener of ``topic``."""
        with self._lock:
            subs = list(self._by_topic.get(topic, ()))
        for loop, event in subs:
            with contextlib.suppress(RuntimeError):  # loop closed
                loop.call_soon_threadsafe(event.set)

    def count(self) -> int:
        """Open listeners (all topics)."""
        with self._lock:
            return sum(len(s) for s in self._by_topic.values())


class InProcessNotifier:
    """Wake-ups inside one process."""

    def __init__(self) -> None:
        self.waiters = Waiters()

    def notify(self, topic: str) -> None:
        self.waiters.wake(topic)

    def listen(self, topic: str) -> contextlib.AbstractAsyncContextManager[asyncio.Event]:
        return self.waiters.listen(topic)

    def close(self) -> None:
        pass


class RedisNotifier:
    """Wake-ups through Redis pub/sub: one subscriber thread per process.

    :attr:`subscribed` is set while Redis has confirmed the thread's subscription (a
    notification published before that reaches no one; the polls' safety interval covers it).
    """

    def __init__(self, url: str) -> None:
        import redis

        self.waiters = Waiters()
        self._url = url
        self._client = redis.Redis.from_url(url, socket_timeout=2)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._start_lock = threading.Lock()
        self.subscribed = threading.Event()

    def notify(self, topic: str) -> None:
        import redis

        with contextlib.suppress(redis.RedisError):
            self._client.publish(PREFIX + topic, b"")

    def listen(self, topic: str) -> contextlib.AbstractAsyncContextManager[asyncio.Event]:
        self._ensure_thread()
        return self.waiters.listen(topic)

    def _ensure_thread(self) -> None:
        with self._start_lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="redis-notify",
                                                daemon=True)
                self._thread.start()

    def _run(self) -> None:
        import redis

        while not self._stop.is_set():
            pubsub = redis.Redis.from_url(self._url).pubsub()
            try:
                pubsub.psubscribe(PREFIX + "*")
                while not self._stop.is_set():
                    msg: Any = pubsub.get_message(timeout=1.0)
                    if msg is not None and msg.get("type") == "psubscribe":
                        self.subscribed.set()
                    elif msg is not None and msg.get("type") == "pmessage":
                        channel = msg["channel"]
                        name = channel.decode() if isinstance(channel, bytes) else str(channel)
                        self.waiters.wake(name[len(PREFIX):])
            except redis.RedisError as exc:  # the polls' safety interval covers the gap
                log.warning("redis notifications interrupted: %s", exc)
                self._stop.wait(1.0)
            finally:
                self.subscribed.clear()
                with contextlib.suppress(redis.RedisError):
                    pubsub.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        self._client.close()


def make_notifier(redis_url: str | None) -> Notifier:
    """The Redis notifier when ``redis_url`` is set, else the in-process one."""
    return RedisNotifier(redis_url) if redis_url else InProcessNotifier()


class NotifyingHub:
    """The live hub, whose ``status`` events also notify the run's topic (``run:<id>``): every
    status change published for the browsers wakes the bridge's commands poll too."""

    def __init__(self, hub: LiveHub, notifier: Notifier) -> None:
        self.hub, self.notifier = hub, notifier

    def publish(self, run_id: int, event: dict[str, Any]) -> None:
        """Publish to the live stream; a status event also notifies ``run:<id>``."""
        self.hub.publish(run_id, event)
        if event.get("type") == "status":
            self.notifier.notify(run_topic(run_id))

    def subscribe(self, run_id: int,
                  ready: asyncio.Event | None = None) -> AsyncIterator[dict[str, Any]]:
        """The live events of a run (see :class:`backend.live.LiveHub`)."""
        return self.hub.subscribe(run_id, ready)

    def close(self) -> None:
        """Release the hub and the notifier."""
        self.hub.close()
        self.notifier.close()


def run_topic(run_id: int) -> str:
    """The topic of a run's state (stop requested, ended)."""
    return f"run:{run_id}"


def device_topic(device_id: int) -> str:
    """The topic of a device's work (a run confirmed for it)."""
    return f"device:{device_id}"
