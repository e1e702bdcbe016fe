"""Background delivery of the journal to the backend, with capped exponential backoff.

The uploader thread sends the oldest pending chunk, then the next, ...; a run's finish report
goes once none of its chunks is pending. Because chunk uploads are idempotent on the backend
(the same run and seq twice is a 200 no-op), a chunk whose answer was lost is simply sent
again: delivery is exactly-once. Retry policy: network errors, 5xx and 429 are retried after
``min(max_delay_s, base_delay_s * 2**attempt)``, or after the answer's ``Retry-After`` if that
is longer (a busy server's 503; still capped at ``max_delay_s``); any other 4xx marks the
item ``rejected`` in the journal with the reason (never retried unchanged). The control loop
never waits for the uploader: they share only the journal.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from bridge.client import ApiResponse, DeliveryApi, LinkError
from bridge.journal import Journal
from bridge.safety import BACKEND_CAUSES

log = logging.getLogger(__name__)


def backoff_delay_s(attempt: int, base_delay_s: float, max_delay_s: float) -> float:
    """Delay before retry number ``attempt`` (0-based): base * 2**attempt, capped."""
    return min(max_delay_s, base_delay_s * 2.0 ** min(attempt, 60))


class Uploader:
    """Delivers journaled chunks and finish reports in a background thread.

    Parameters
    ----------
    journal : the journal to drain.
    api : the backend (a :class:`~bridge.client.BackendClient` in service).
    base_delay_s, max_delay_s : backoff of retries.
    idle_s : how often to look at the journal when nothing woke the thread.

    Attributes
    ----------
    delays_s : every backoff delay waited so far (for monitoring and tests).
    """

    def __init__(self, journal: Journal, api: DeliveryApi, *, base_delay_s: float = 0.2,
                 max_delay_s: float = 10.0, idle_s: float = 0.5) -> None:
        self.journal = journal
        self.api = api
        self.base_delay_s = base_delay_s
        self.max_delay_s = max_delay_s
        self.idle_s = idle_s
        self.delays_s: list[float] = []
        self.compat_causes = True
        self._attempt = 0
        self._retry_after_s: float | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the thread."""
        self._thread = threading.Thread(target=self._run, name="uploader", daemon=True)
        self._thread.start()

    def wake(self) -> None:
        """Something new is journaled: look now."""
        self._wake.set()

    def stop(self) -> None:
        """Stop the thread (pending items stay in the journal for the next start)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join()

    def drain(self, timeout_s: float) -> bool:
        """Wait until nothing is pending (True) or ``timeout_s`` passed (False)."""
        deadline = threading.Event()
        waited = 0.0
        while self.journal.pending_count():
            if waited >= timeout_s:
                return False
            self.wake()
            deadline.wait(0.05)
            waited += 0.05
        return True

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                outcome = self.deliver_one()
            except Exception:  # never let the thread die: log and back off
                log.exception("uploader error")
                outcome = "retry"
            if outcome == "retry_now":
                continue
            if outcome == "idle":
                self._wake.wait(self.idle_s)
                self._wake.clear()
            elif outcome == "retry":
                delay = backoff_delay_s(self._attempt, self.base_delay_s, self.max_delay_s)
                if self._retry_after_s is not None:  # the server said when: not sooner
                    delay = min(self.max_delay_s, max(delay, self._retry_after_s))
                    self._retry_after_s = None
                self._attempt += 1
                self.delays_s.append(delay)
                self._stop.wait(delay)

    def deliver_one(self) -> str:
        """Try to deliver one item: "sent", "rejected", "retry" or "idle" (nothing to do)."""
        chunk = self.journal.next_chunk()
        if chunk is not None:
            return self._settle(
                lambda: self.api.put_chunk(chunk.run_id, chunk.seq, chunk.body),
                lambda state, err: self.journal.mark_chunk(chunk.run_id, chunk.seq, state, err),
                f"chunk {chunk.run_id}/{chunk.seq}")
        finish = self.journal.next_finish()
        if finish is not None:
            cause = finish.report.get("stop_cause")
            if cause is not None and cause not in BACKEND_CAUSES and self.compat_causes:
                return self._send_finish_compat(finish.run_id, finish.report)
            return self._settle(
                lambda: self.api.finish(finish.run_id, finish.report),
                lambda state, err: self.journal.mark_finish(finish.run_id, state, err),
                f"finish {finish.run_id}")
        return "idle"

    def _send_finish_compat(self, run_id: int, report: dict[str, Any]) -> str:
        """Send a finish with one of the bridge's own causes; if the backend rejects that
        cause (422), keep the report but send ``bridge_error`` instead."""
        try:
            resp = self.api.finish(run_id, report)
        except LinkError:
            return "retry"
        if resp.status == 422:
            log.warning("run %s: backend does not know stop cause %r; sending bridge_error",
                        run_id, report["stop_cause"])
            self.journal.replace_finish(run_id, {**report, "stop_cause": "bridge_error"})
            return "retry_now"
        return self._settle(lambda: resp, lambda state, err: self.journal.mark_finish(
            run_id, state, err), f"finish {run_id}")

    def _settle(self, send: Callable[[], ApiResponse], mark: Callable[[str, str | None], None],
                what: str) -> str:
        try:
            resp = send()
        except LinkError as exc:
            log.info("%s: link error, will retry: %s", what, exc)
            return "retry"
        if resp.ok:
            mark("sent", None)
            self._attempt = 0
            return "sent"
        if resp.retryable:
            log.info("%s: %s, will retry", what, resp.detail())
            self._retry_after_s = resp.retry_after_s
            return "retry"
        log.error("%s rejected by the backend: %s", what, resp.detail())
        mark("rejected", resp.detail())
        self._attempt = 0
        return "rejected"
