"""``nmes bench bridge``: real-time soak of the bridge at 200 Hz (RISE on the simulated knee).

Consecutive controlled runs of 60 s (the protocol's length) on the real monotonic clock, with
the journal on (chunks committed by the writer thread to SQLite in WAL mode), until
``--duration-s`` (default 600 s) of control has run. Beside the loop a helper thread does
the GIL work of a busy bridge helper (JSON encoding of chunk-sized payloads every 50 ms, the
uploader's kind of work, heavier), because what delays a Python control thread on a loaded
machine is a helper preempted while it holds the GIL (bridge/realtime.py). Runs cycle through
three variants, so all see the same background load: normal scheduling, a ``SCHED_FIFO``
control thread alone (helpers normal) and the bridge's policy (``nmes bridge``: helpers
FIFO at a lower priority, 1 ms switch interval); when FIFO is not permitted every run is
normal. Per variant: missed deadlines (goal < 0.1 %), tick compute p50 / p99 (goal
p99 < 1 ms; it includes the virtual knee's integration, which real hardware replaces with
I/O) and wake-up lateness (jitter), as medians over runs plus the aggregate.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import threading
from pathlib import Path
from typing import Any

RUN_S = 60.0
"""Length of one run of the soak (s); --duration-s below 2 runs gives one variant only."""
GOAL_MISSED_FRACTION = 0.001
GOAL_TICK_P99_MS = 1.0
VARIANTS = ("normal", "fifo_control", "fifo")
"""Normal scheduling, a FIFO control thread alone, the bridge's process policy."""


def helper_load(stop: threading.Event) -> None:
    """GIL work of a busy helper thread until ``stop``: encode and decode chunk-sized JSON."""
    payload = [{"t_s": k * 0.005, "ref_deg": 20.0, "angle_deg": 19.5, "pw_us": 120.0}
               for k in range(3000)]
    while not stop.wait(0.05):
        json.loads(json.dumps(payload))


def soak_plan(run_id: int, duration_s: float) -> dict[str, Any]:
    """A controlled sine run with the first empirical gain set of the paper."""
    return {
        "run_id": run_id, "kind": "controlled", "condition": "healthy", "reference": "sine",
        "gains": {"alpha1": 1.0, "alpha2": 2.0, "ks": 30.0, "beta": 5.0},
        "pw0_us": 120.0, "pw_upper_us": 250.0, "duration_s": duration_s, "current_ma": 80.0,
        "frequency_hz": 25.0, "ts_s": 0.005, "tau_s": 0.02,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Soak the runner; return medians over 60 s runs and the aggregate figures (with
    ``--device``: :mod:`nmes_cli.bench_rehastim`)."""
    if getattr(args, "device", ""):
        from nmes_cli.bench_rehastim import run as run_device

        return run_device(args)
    from bridge.clock import MonotonicClock
    from bridge.drivers import SimulatedDevice
    from bridge.journal import ChunkBuffer, Journal, JournalWriter
    from bridge.plan import RunPlan
    from bridge.realtime import clear_process_realtime, set_process_realtime, set_realtime
    from bridge.runner import Runner
    from bridge.safety import MAX_PW_HOLD_LIMIT_S, SafetyConfig

    total_s = float(getattr(args, "duration_s", None) or 600.0)
    run_s = min(RUN_S, total_s / 3)  # at least one run of each variant
    clock = MonotonicClock()
    # the soak measures the loop: the hold rule at its widest, so that it seldom stops itself
    config = SafetyConfig(link_lost_s=None, max_pw_hold_s=MAX_PW_HOLD_LIMIT_S)
    outcomes: dict[str, list[Any]] = {v: [] for v in VARIANTS}
    fifo_ok = set_realtime() and set_realtime(None)
    stop_load = threading.Event()
    load = threading.Thread(target=helper_load, args=(stop_load,), name="helper-load",
                            daemon=True)
    load.start()
    with tempfile.TemporaryDirectory() as tmp:
        journal = Journal(Path(tmp) / "journal.sqlite3")
        writer = JournalWriter(journal)
        sim = SimulatedDevice.from_preset("healthy", 1, clock)
        runner = Runner(sim.device(), clock, config=config)
        remaining, run_id = total_s, 0
        while remaining > 1e-9:
            run_id += 1
            plan_json = soak_plan(run_id, min(run_s, remaining))
            variant = VARIANTS[(run_id - 1) % len(VARIANTS)] if fifo_ok else "normal"
            journal.open_run(run_id, plan_json)
            buf = ChunkBuffer(run_id, writer)
            if variant == "fifo_control":
                set_realtime()
            elif variant == "fifo":
                set_process_realtime()
            try:
                outcome = runner.execute(RunPlan.from_json(plan_json, config), buf)
            finally:
                clear_process_realtime()
            outcomes[variant].append(outcome)
            buf.flush()
            writer.submit("finish_run", run_id, {"status": outcome.status})
            remaining -= run_s
            sim.knee.rest(0.0)
        writer.close()
        stop_load.set()
        journaled = sum(len(c["t_s"]) for r in range(1, run_id + 1)
                        for c in journal.chunks_of(r))
        journal.close()
    result: dict[str, Any] = {"soak_s": total_s, "samples_journaled": journaled,
                              "fifo_available": fifo_ok}
    for variant, runs in outcomes.items():
        if runs:
            result.update({f"{variant}_{k}": v for k, v in summarize(runs).items()})
    return result


def summarize(outcomes: list[Any]) -> dict[str, Any]:
    """Medians over runs and aggregate figures of one scheduling variant."""
    timings = [o.timing for o in outcomes]
    n_ticks = sum(t.n_ticks for t in timings)
    missed = sum(t.missed_deadlines for t in timings)
    fraction = missed / max(1, n_ticks + missed)
    p99_worst = max(t.tick_p99_ms for t in timings)
    return {
        "runs": len(outcomes), "ticks": n_ticks,
        "missed_deadlines": missed, "missed_percent": round(100 * fraction, 4),
        "tick_p50_ms_median": round(statistics.median(t.tick_p50_ms for t in timings), 4),
        "tick_p99_ms_median": round(statistics.median(t.tick_p99_ms for t in timings), 4),
        "tick_p99_ms_worst_run": round(p99_worst, 4),
        "tick_max_ms": round(max(t.tick_max_ms for t in timings), 3),
        "jitter_p99_ms_median": round(statistics.median(t.jitter_ms for t in timings), 4),
        "late_p50_ms_median": round(statistics.median(t.late_p50_ms for t in timings), 4),
        "goal_missed_below_0.1_percent": fraction < GOAL_MISSED_FRACTION,
        "goal_tick_p99_below_1_ms": p99_worst < GOAL_TICK_P99_MS,
    }
