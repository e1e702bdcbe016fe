"""The bridge service: claim confirmed runs, execute them in real time, deliver their data.

Threads: the main thread claims runs and runs the real-time loop; the journal writer commits
chunks; the uploader delivers them; a heartbeat thread keeps the backend informed; during a
run a command poller keeps one ``commands`` long poll open and turns a browser stop into a
:class:`~bridge.safety.StopSignal` request, which the next control tick obeys.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.client import ApiResponse, BackendClient, LinkError
from bridge.clock import Clock, MonotonicClock
from bridge.drivers import Device
from bridge.journal import (
    DEFAULT_CHUNK_MAX_S,
    DEFAULT_CHUNK_SAMPLES,
    ChunkBuffer,
    Journal,
    JournalWriter,
)
from bridge.plan import RunPlan
from bridge.realtime import as_helper
from bridge.runner import RunEnd, Runner, SampleHook
from bridge.safety import LinkMonitor, PlanRefusedError, SafetyConfig, StopCause, StopSignal
from bridge.uploader import Uploader, backoff_delay_s

log = logging.getLogger(__name__)
HEARTBEAT_RETRY_S = 0.5
"""A failed heartbeat is sent again after this (s), not a full period later: the link rule
(3 s) counts from the last answer."""


@dataclass(frozen=True)
class BridgeConfig:
    """Settings of one bridge process.

    Attributes
    ----------
    backend_url, token : where the backend is and the device's API token.
    journal_path : the local SQLite journal.
    safety : limits of the local safety rules.
    chunk_samples, chunk_max_s : samples and run time (s) per journaled / uploaded chunk, at
        most (what a killed bridge loses is the chunk being filled).
    claim_wait_s, command_wait_s : long-poll lengths (claim, commands).
    heartbeat_s : heartbeat period.
    start_timeout_s : how long to keep trying ``started`` before giving the run back.
    upload_base_delay_s, upload_max_delay_s : uploader backoff.
    drain_s : how long to wait for pending uploads when shutting down.
    """

    backend_url: str
    token: str
    journal_path: Path
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    chunk_samples: int = DEFAULT_CHUNK_SAMPLES
    chunk_max_s: float = DEFAULT_CHUNK_MAX_S
    claim_wait_s: float = 5.0
    command_wait_s: float = 10.0
    heartbeat_s: float = 2.0
    start_timeout_s: float = 5.0
    upload_base_delay_s: float = 0.2
    upload_max_delay_s: float = 5.0
    drain_s: float = 10.0


class _Heartbeat(threading.Thread):
    def __init__(self, bridge: Bridge) -> None:
        super().__init__(name="heartbeat", daemon=True)
        self.bridge = bridge
        self.client = bridge.new_client()

    def run(self) -> None:
        b = self.bridge
        wait_s = b.config.heartbeat_s
        while not b.stopped.wait(wait_s):
            run_id = b.current_run_id
            wait_s = b.config.heartbeat_s
            try:
                resp = self.client.heartbeat("running" if run_id else "idle", run_id)
            except LinkError as exc:
                log.debug("heartbeat failed: %s", exc)
                wait_s = min(wait_s, HEARTBEAT_RETRY_S)
            else:
                if not resp.ok:  # a busy backend: again when it says, within the link rule
                    wait_s = min(wait_s, max(HEARTBEAT_RETRY_S, resp.retry_after_s or 0.0))
        self.client.close()


class _CommandPoller(threading.Thread):
    """Keeps a ``commands`` long poll open for one run; a stop becomes a signal request."""

    def __init__(self, bridge: Bridge, run_id: int, signal: StopSignal) -> None:
        super().__init__(name=f"commands-{run_id}", daemon=True)
        self.run_id = run_id
        self.signal = signal
        self.wait_s = bridge.config.command_wait_s
        self.client = bridge.new_client()
        self.done = threading.Event()

    def run(self) -> None:
        as_helper()  # created by the control thread, whose priority it inherited
        while not self.done.is_set():
            try:
                resp = self.client.commands(self.run_id, self.wait_s)
            except LinkError:
                self.done.wait(0.1)
                continue
            if self.done.is_set():
                break
            if resp.ok and isinstance(resp.body, dict) and resp.body.get("stop"):
                log.warning("run %s: stop requested (%s)", self.run_id, resp.body.get("cause"))
                self.signal.request(StopCause.BROWSER_STOP)
                break
            if not resp.ok:
                self.done.wait(0.5)
        self.client.close()


class Bridge:
    """One bridge process: a device, a journal, a backend.

    Parameters
    ----------
    config : settings.
    device : the chair's hardware (or a simulated device).
    clock : the real clock in service.
    on_sample : optional per-sample hook (live view).
    """

    def __init__(self, config: BridgeConfig, device: Device, *, clock: Clock | None = None,
                 on_sample: SampleHook | None = None) -> None:
        self.config = config
        self.device = device
        self.clock = clock or MonotonicClock()
        self.on_sample = on_sample
        self.link = LinkMonitor()
        self.stopped = threading.Event()
        self.current_run_id: int | None = None
        self.current_signal: StopSignal | None = None
        self.outcomes: list[RunEnd] = []
        self.journal = Journal(config.journal_path)
        self.uploader = Uploader(self.journal, self.new_client(),
                                 base_delay_s=config.upload_base_delay_s,
                                 max_delay_s=config.upload_max_delay_s)
        self.writer = JournalWriter(self.journal, on_commit=self.uploader.wake)
        self.client = self.new_client()
        self._heartbeat = _Heartbeat(self)

    def new_client(self) -> BackendClient:
        """A backend client (one per thread) that touches the link monitor."""
        return BackendClient(self.config.backend_url, self.config.token, link=self.link)

    # ---------------------------------------------------------------------------- life cycle
    def start(self) -> list[int]:
        """Close runs a previous process left running, start delivery; returns those run ids."""
        recovered = self.journal.recover_interrupted(StopCause.BRIDGE_RESTART.value)
        for run_id in recovered:
            log.warning("run %s was interrupted by a bridge restart: reported stopped", run_id)
        self.uploader.start()
        self._heartbeat.start()
        return recovered

    def request_shutdown(self) -> None:
        """Stop the current run (PW 0 within a tick) and leave the claim loop."""
        self.stopped.set()
        signal = self.current_signal
        if signal is not None:
            signal.request(StopCause.BRIDGE_SHUTDOWN)

    def close(self) -> bool:
        """Flush the journal, wait up to ``drain_s`` for uploads, stop the threads.

        Returns True if everything journaled was delivered.
        """
        self.stopped.set()
        self.writer.flush(self.config.drain_s)
        delivered = self.uploader.drain(self.config.drain_s)
        self.uploader.stop()
        self.writer.close()
        self.client.close()
        self.journal.close()
        return delivered

    def run_forever(self) -> None:
        """Claim and execute runs until :meth:`request_shutdown`."""
        attempt = 0
        while not self.stopped.is_set():
            try:
                self.claim_and_run(self.config.claim_wait_s)
                attempt = 0
            except LinkError as exc:
                delay = backoff_delay_s(attempt, 0.5, 5.0)
                attempt += 1
                log.warning("backend unreachable (%s); retrying in %.1f s", exc, delay)
                self.stopped.wait(delay)

    # -------------------------------------------------------------------------------- runs
    def claim_and_run(self, wait_s: float) -> RunEnd | None:
        """Claim the next confirmed run (long poll ``wait_s``) and execute it.

        Returns its outcome, or None if no run came, the plan was refused or the backend did
        not acknowledge the start. Raises :class:`~bridge.client.LinkError` if the backend
        cannot be reached for the claim.
        """
        resp = self.client.next_run(wait_s)
        if resp.status == 204 or self.stopped.is_set():
            return None
        if not resp.ok or not isinstance(resp.body, dict):
            if resp.retryable:  # a busy or restarting backend: expected, retried as told
                log.warning("claim not served, retrying: %s", resp.detail())
                self.stopped.wait(min(resp.retry_after_s or 1.0, 5.0))
            else:
                log.error("claim failed: %s", resp.detail())
                self.stopped.wait(1.0)
            return None
        plan_json: dict[str, Any] = resp.body
        run_id = int(plan_json.get("run_id", -1))
        try:
            plan = RunPlan.from_json(plan_json, self.config.safety)
        except PlanRefusedError as exc:
            self._refuse(run_id, plan_json, str(exc))
            return None
        self.journal.open_run(plan.run_id, plan_json)
        if not self._acknowledge_start(plan.run_id):
            self.journal.discard_run(plan.run_id)
            return None
        return self._execute(plan)

    def _refuse(self, run_id: int, plan_json: dict[str, Any], reason: str) -> None:
        log.error("run %s refused: %s", run_id, reason)
        if run_id < 0:
            return
        self.journal.open_run(run_id, plan_json)
        self.writer.submit("finish_run", run_id, {
            "status": "stopped", "stop_cause": StopCause.PLAN_REFUSED.value, "stop_t_s": 0.0,
            "n_chunks": 0, "n_samples": 0, "timing": None, "rho_result": None})

    def _acknowledge_start(self, run_id: int) -> bool:
        deadline = time.monotonic() + self.config.start_timeout_s
        attempt = 0
        while time.monotonic() < deadline and not self.stopped.is_set():
            try:
                resp: ApiResponse = self.client.started(run_id)
            except LinkError as exc:
                log.warning("run %s: started not acknowledged (%s)", run_id, exc)
            else:
                if resp.ok:
                    return True
                if not resp.retryable:
                    log.error("run %s: backend refused the start: %s", run_id, resp.detail())
                    return False
            self.stopped.wait(backoff_delay_s(attempt, 0.2, 1.0))
            attempt += 1
        return False

    def _execute(self, plan: RunPlan) -> RunEnd:
        signal = StopSignal()
        self.current_signal, self.current_run_id = signal, plan.run_id
        if self.stopped.is_set():
            signal.request(StopCause.BRIDGE_SHUTDOWN)
        poller = _CommandPoller(self, plan.run_id, signal)
        poller.start()
        chunk = min(self.config.chunk_samples, plan.max_chunk_samples)
        buf = ChunkBuffer(plan.run_id, self.writer, chunk, self.config.chunk_max_s)
        runner = Runner(self.device, self.clock, config=self.config.safety, signal=signal,
                        link=self.link, on_sample=self.on_sample)
        log.info("run %s (%s) starts: %.0f s at Ts = %.3f s", plan.run_id, plan.kind,
                 plan.duration_s, plan.ts_s)
        try:
            outcome = runner.execute(plan, buf)
        finally:
            poller.done.set()
            buf.flush()
            self.current_signal, self.current_run_id = None, None
        self.writer.submit("finish_run", plan.run_id, finish_report(outcome, buf.n_chunks))
        self.outcomes.append(outcome)
        log.info("run %s %s%s: %d samples in %d chunks, tick p99 %.3f ms, %d missed%s",
                 plan.run_id, outcome.status,
                 f" ({outcome.stop_cause} at {outcome.stop_t_s:.3f} s)" if outcome.stop_cause
                 else "", outcome.n_samples, buf.n_chunks, outcome.timing.tick_p99_ms,
                 outcome.timing.missed_deadlines,
                 f"; {outcome.stall.describe()}" if outcome.stall else "")
        return outcome


def finish_report(outcome: RunEnd, n_chunks: int) -> dict[str, Any]:
    """The body of ``POST runs/{id}/finish`` for a run's outcome (a ``deadline_missed`` stop's
    :class:`~bridge.runner.Stall` goes in ``timing.stall``)."""
    timing: dict[str, Any] = dict(outcome.timing.report())
    if outcome.stall is not None:
        timing["stall"] = outcome.stall.report()
    report = {"status": outcome.status, "stop_cause": outcome.stop_cause,
              "stop_t_s": outcome.stop_t_s, "n_chunks": n_chunks,
              "n_samples": outcome.n_samples, "timing": timing,
              "rho_result": outcome.rho_result}
    if outcome.delivered_frequency_hz is not None:
        report["delivered_frequency_hz"] = outcome.delivered_frequency_hz
    return report
