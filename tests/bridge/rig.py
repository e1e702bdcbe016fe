"""The bridge tests' rig: simulated clock and knee, plans, faulty sensors (hardware fakes).

Tests import these; the folder's ``conftest`` gives the fixtures ``rig`` and ``backend``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.clock import SimulatedClock
from bridge.drivers import Device, Goniometer, LatchingStopButton, SimulatedDevice
from bridge.journal import ChunkBuffer, Journal, JournalWriter
from bridge.plan import RunPlan
from bridge.runner import RunEnd, Runner, SampleHook
from bridge.safety import LinkMonitor, SafetyConfig, StopSignal
from nmes.plant import VirtualKnee

OFFLINE = SafetyConfig(link_lost_s=None)


def controlled_plan(**overrides: Any) -> dict[str, Any]:
    """A plan JSON for a controlled run (healthy, sine, 10 s unless overridden)."""
    plan: dict[str, Any] = {
        "run_id": 1, "session_id": 1, "status": "claimed", "condition": "healthy",
        "kind": "controlled", "reference": "sine",
        "gains": {"alpha1": 1.0, "alpha2": 2.0, "ks": 30.0, "beta": 5.0},
        "gains_source": "empirical", "pw0_us": 120.0, "pw_upper_us": 250.0, "duration_s": 10.0,
        "current_ma": 80.0, "frequency_hz": 25.0, "ts_s": 0.005, "tau_s": 0.02,
        "resting_angle_deg": 0.0, "seed": None, "rho_min_us": None, "rho_max_us": None,
        "mode": None, "pw_us": None, "theta_min_deg": 10.0, "theta_max_deg": 40.0,
        "max_chunk_samples": 4000,
    }
    plan.update(overrides)
    return plan


class FaultyGoniometer:
    """A goniometer that develops a fault at ``from_s`` (clock time): a fake of broken hardware.

    ``fault`` maps the true reading to the faulty one (None = signal missing).
    """

    def __init__(self, inner: Goniometer, clock: SimulatedClock, from_s: float,
                 fault: Callable[[float], float | None]) -> None:
        self.inner, self.clock, self.from_s, self.fault = inner, clock, from_s, fault

    def read_angle_deg(self) -> float | None:
        value = self.inner.read_angle_deg()
        if self.clock.now() >= self.from_s - 1e-9 and value is not None:
            return self.fault(value)
        return value


class SlowGoniometer:
    """A goniometer whose reads take ``delay_s`` of (simulated) time from ``from_s`` on."""

    def __init__(self, inner: Goniometer, clock: SimulatedClock, from_s: float,
                 delay_s: float) -> None:
        self.inner, self.clock, self.from_s, self.delay_s = inner, clock, from_s, delay_s

    def read_angle_deg(self) -> float | None:
        if self.clock.now() >= self.from_s - 1e-9:
            self.clock.advance(self.delay_s)
        return self.inner.read_angle_deg()


@dataclass
class Rig:
    """A simulated chair: clock, knee, device, journal; runs plans and collects the results."""

    tmp_path: Path
    clock: SimulatedClock = field(default_factory=SimulatedClock)
    condition: str = "healthy"
    seed: int = 7
    sim: SimulatedDevice = field(init=False)
    button: LatchingStopButton = field(default_factory=LatchingStopButton)
    signal: StopSignal = field(default_factory=StopSignal)
    goniometer: Goniometer | None = None
    journal: Journal = field(init=False)
    runner: Runner | None = None

    def __post_init__(self) -> None:
        self.sim = SimulatedDevice(VirtualKnee.from_preset(self.condition, self.seed),
                                   self.clock, record_commands=True)
        self.journal = Journal(self.tmp_path / "journal.db")

    def run(self, plan_json: dict[str, Any], *, config: SafetyConfig = OFFLINE,
            link: LinkMonitor | None = None, on_sample: SampleHook | None = None,
            ) -> tuple[RunEnd, Runner]:
        plan = RunPlan.from_json(plan_json, config)
        device = Device(self.sim, self.goniometer or self.sim, self.button)
        runner = Runner(device, self.clock, config=config, signal=self.signal, link=link,
                        on_sample=on_sample, pause_gc=False)
        self.runner = runner
        writer = JournalWriter(self.journal)
        self.journal.open_run(plan.run_id, plan_json)
        buf = ChunkBuffer(plan.run_id, writer)
        outcome = runner.execute(plan, buf)
        buf.flush()
        writer.close()
        return outcome, runner

    def samples(self, run_id: int = 1) -> dict[str, list[float]]:
        """Every journaled sample of a run, column by column."""
        cols: dict[str, list[float]] = {"t_s": [], "ref_deg": [], "angle_deg": [], "pw_us": []}
        for chunk in self.journal.chunks_of(run_id):
            for name in cols:
                cols[name].extend(chunk[name])
        return cols

    def pw_commands_from(self, t_s: float) -> list[float]:
        """Every PW commanded at or after clock time ``t_s``."""
        assert self.sim.commands is not None
        return [pw for when, pw in self.sim.commands if when >= t_s - 1e-9]

    def last_positive_pw_time(self) -> float:
        """Clock time of the last command with PW > 0."""
        assert self.sim.commands is not None
        return max((when for when, pw in self.sim.commands if pw > 0), default=-math.inf)
