"""``nmes bench tuning`` (the default target): identification + IGA against the paper's times.

Measures, in one process, the median wall time over ``--repeats`` of the session pipeline
(:func:`nmes.pipeline.prepare_session`: the ensemble of ``members`` models, the IGA on their
robust cost in the first session's trust region, the candidates re-simulated on every member's
reference path):
- ``first_session_s``: on a 60 s identification run of a healthy virtual knee and its two
  closed-loop segments, then the IGA first-session preset for the sine and the step;
  goal <= 3 s, paper about 15 min;
- ``later_session_s``: on about 50,000 recorded samples of past data (the identification runs
  and four 60 s tuned-gain controlled runs at 0.005 s), then the IGA later-session preset for
  both references; goal <= 10 s, paper about 1 h;
- ``sim_runs_per_s``: 60 s closed-loop runs per second of the batched fast path (200 gain sets
  in one call, 2 threads) on the trained default model, and on a 2-250-1 network
  (``sim_runs_per_s_h250``, the paper's size); goal >= 200.
The recordings are produced by the virtual knee before any clock starts. The first call of
the fast kernel (compile, or load from numba's cache) is timed apart (``kernel_warm_up_s``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from nmes import paper

PAPER_FIRST_SESSION_S = 15 * 60.0
"""The paper: identification and IGA in the first session took about 15 min."""
PAPER_LATER_SESSION_S = 3600.0
"""The paper: identification and IGA before a later session took about 1 h."""
PAST_RUN_GAINS = ((3.07, 4.37, 21.73, 1.56), (2.61, 3.34, 48.94, 1.78))
SIM_BATCH = 200


def _session_data(seed: int) -> tuple[Any, list[Any], list[Any]]:
    """rho tests, the identification run and four controlled runs of one virtual patient."""
    from nmes.control import RiseController
    from nmes.plant import VirtualKnee
    from nmes.protocols import (
        ControlledRun,
        IdentificationRun,
        closed_loop_segments,
        execute,
        run_rho_tests,
    )

    knee = VirtualKnee.from_preset("healthy", seed)
    rho, _tests = run_rho_tests(knee, "healthy")
    ident = [execute(IdentificationRun(rho.rho_min_us, rho.rho_max_us, "healthy", seed), knee,
                     name="identification")]
    knee.rest(paper.REST_BETWEEN_RUNS_S)
    for i, program in enumerate(closed_loop_segments(rho.rho_min_us, rho.rho_max_us,
                                                     "healthy")):
        ident.append(execute(program, knee, name=f"identification-closed-loop{i + 1}"))
        knee.rest(paper.REST_BETWEEN_RUNS_S)
    controlled = []
    for i, (reference, gains) in enumerate([(r, g) for g in PAST_RUN_GAINS
                                            for r in ("sine", "step")]):
        ctrl = RiseController(*gains, pw0_us=rho.rho_min_us, pw_upper_us=rho.rho_max_us)
        controlled.append(execute(ControlledRun(ctrl, reference, "healthy"), knee,
                                  name=f"tuned-{i}-{reference}"))
        knee.rest(paper.REST_BETWEEN_RUNS_S)
    return rho, ident, [*ident, *controlled]


def _session_s(recordings: list[Any], rho: Any, preset: str) -> tuple[float, float, Any]:
    from nmes.pipeline import HistoryRun, SessionRequest, prepare_session

    history = [HistoryRun(r, "tuned" if r.name.startswith("tuned") else "identification")
               for r in recordings]
    start = time.perf_counter()
    trained: list[float] = []
    prepared = prepare_session(
        SessionRequest(history, "healthy", rho.rho_min_us, rho.rho_max_us, preset, seed=0),
        tuning_progress=lambda _ref: lambda _g, _c: trained.append(time.perf_counter()))
    return (time.perf_counter() - start, (trained[0] if trained else start) - start,
            prepared.model.narx[0])


def _h250_model() -> Any:
    """A 2-250-1 network with moderate random weights: the paper's size, bounded output."""
    from nmes.narx import NarxMlp

    rng = np.random.default_rng(0)
    return NarxMlp(1, 1, 0.02, w1=rng.normal(size=(250, 2)), b1=rng.normal(size=250),
                   w2=rng.normal(size=250) / 250, b2=0.0, x_mean=np.array([150.0, 20.0]),
                   x_std=np.array([50.0, 15.0]), y_mean=20.0, y_std=15.0)


def _runs_per_s(model: Any, rho_min_us: float, pw_upper_us: float, repeats: int) -> float:
    from nmes.simulation import simulate_closed_loop
    from nmes.tuning import DEFAULT_BOX

    gains = DEFAULT_BOX.sample(np.random.default_rng(0), SIM_BATCH)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        simulate_closed_loop(model, gains, "sine", pw0_us=rho_min_us, pw_upper_us=pw_upper_us,
                             fast=True)
        times.append(time.perf_counter() - start)
    return SIM_BATCH / statistics.median(times)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Median first- and later-session times, simulation throughput, the paper's times."""
    from nmes.identification.ensemble import ENSEMBLE_MEMBERS
    from nmes.simulation import fast_precision, warm_up

    repeats = max(1, int(getattr(args, "repeats", 5)))
    warm_s = warm_up()
    rho, first_recs, later_recs = _session_data(seed=0)
    first, first_train, later, later_train = [], [], [], []
    narx = None
    for _ in range(repeats):
        total, train_s, narx = _session_s(first_recs, rho, "first-session")
        first.append(total)
        first_train.append(train_s)
        total, train_s, _ = _session_s(later_recs, rho, "later-session")
        later.append(total)
        later_train.append(train_s)
    first_s, later_s = statistics.median(first), statistics.median(later)
    sim = _runs_per_s(narx, rho.rho_min_us, rho.rho_max_us, repeats)
    sim_h250 = _runs_per_s(_h250_model(), rho.rho_min_us, rho.rho_max_us, repeats)
    return {
        "first_session_s": round(first_s, 2),
        "first_session_train_s": round(statistics.median(first_train), 2),
        "later_session_s": round(later_s, 2),
        "later_session_train_s": round(statistics.median(later_train), 2),
        "later_session_recorded_samples": int(sum(len(r) for r in later_recs)),
        "sim_runs_per_s": round(sim, 1),
        "sim_runs_per_s_h250": round(sim_h250, 1),
        "sim_precision": fast_precision(narx) if narx is not None else None,
        "kernel_warm_up_s": round(warm_s, 3),
        "paper_first_session_s": PAPER_FIRST_SESSION_S,
        "paper_later_session_s": PAPER_LATER_SESSION_S,
        "first_session_speedup": round(PAPER_FIRST_SESSION_S / first_s, 1),
        "later_session_speedup": round(PAPER_LATER_SESSION_S / later_s, 1),
        "members": ENSEMBLE_MEMBERS,
        "goals": {"first_session_s": 3.0, "later_session_s": 10.0, "sim_runs_per_s": 200.0},
        "repeats": repeats,
    }
