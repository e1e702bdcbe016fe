"""``nmes bench core``: speed of the virtual knee and of one controlled run on it.

Measures, side by side in one process, the median wall time over ``--repeats`` of
- a 60 s controlled RISE sine run of a healthy virtual knee (12,000 ticks at 5 ms, plant at its
  fixed 1 ms step, controller, executor and recording included), and
- the plant alone over the same 60 s (the PW of that run replayed open loop in 5 ms calls),
and the real-time factor (simulated seconds per wall second) of each.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

RUN_S = 60.0
GAINS = (3.07, 4.37, 21.73, 1.56)
"""The paper's tuned gains for H1's sine (session v)."""


def _controlled_run_s(seed: int) -> tuple[float, list[float]]:
    from nmes.control import RiseController
    from nmes.plant import VirtualKnee
    from nmes.protocols import ControlledRun, execute

    knee = VirtualKnee.from_preset("healthy", seed)
    ctrl = RiseController(*GAINS, pw0_us=140.0, pw_upper_us=260.0)
    program = ControlledRun(ctrl, "sine", "healthy", duration_s=RUN_S)
    start = time.perf_counter()
    rec = execute(program, knee)
    return time.perf_counter() - start, rec.pw_us.tolist()


def _plant_only_s(seed: int, pws: list[float]) -> float:
    from nmes.plant import VirtualKnee

    knee = VirtualKnee.from_preset("healthy", seed)
    start = time.perf_counter()
    for pw in pws:
        knee.read_angle_deg()
        knee.set_pw(pw)
        knee.advance(0.005)
    return time.perf_counter() - start


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Median times of a 60 s controlled run and of the plant alone; real-time factors."""
    repeats = max(1, int(getattr(args, "repeats", 5)))
    run_times, plant_times = [], []
    for _ in range(repeats):
        elapsed, pws = _controlled_run_s(seed=0)
        run_times.append(elapsed)
        plant_times.append(_plant_only_s(0, pws))
    run_s, plant_s = statistics.median(run_times), statistics.median(plant_times)
    result = {
        "controlled_run_60s_s": round(run_s, 4),
        "plant_only_60s_s": round(plant_s, 4),
        "controlled_real_time_factor": round(RUN_S / run_s, 1),
        "plant_real_time_factor": round(RUN_S / plant_s, 1),
        "repeats": repeats,
    }
    if not getattr(args, "json", False):
        print(f"60 s controlled run: {run_s:.3f} s ({RUN_S / run_s:.0f}x real time); "
              f"plant alone: {plant_s:.3f} s ({RUN_S / plant_s:.0f}x real time)")
    return result
