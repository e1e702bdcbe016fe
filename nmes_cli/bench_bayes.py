"""``nmes bench bayes``: time of the safe Bayesian optimiser's proposal (nmes.bayes).

A patient with 10 past sessions: per reference 20 own runs (a tuned and an empirical run per
session) and, as the population prior, 80 runs of 4 other patients of the condition. The prior
is the pipeline's ensemble (4 default models) trained on a healthy virtual knee's
identification run, its members' spread the prior's uncertainty; the runs' outcomes
are that model's own predictions for 20 random gain sets with 20 % log-normal noise, at least
half of each run in the band and at most 30 % at the bound (the time depends on the number of
runs and candidates, not on their values). Measured, median over ``--repeats``:
``proposal_s``, both references' proposals of one session (each simulates about 600 candidate
and observed gain sets on each of the 4 members and fits three GPs); goal <= 2 s; beside it
``proposal_cpu_s``, the CPU time of the process over the same calls (all its threads: on a
loaded machine the wall time measures the other work as well, the CPU time does not) and the
1-minute load average. The model's training and the first kernel call are outside the clock.

With ``--platform``, also the worker's proposal step as the clinic runs it
(``workers.steps._propose_step``): a throwaway SQLite database at ``alembic upgrade head``
with a patient of 10 closed sessions and 2 other patients of the clinic with 10 sessions each,
stored through the backend's services (``tests.integration.seeding``: per session a tuned sine,
a tuned step and an empirical sine run, here of 60 s as in the clinic); ``platform_s`` is the
median wall time of loading the evidence the job names (``backend.services.evidence``) and
both references' ``nmes.bayes.platform.session_proposal`` on the same ensemble, with 30 gain
sets standing for the IGA's ranked candidates (``platform_cpu_s`` its CPU time). The seeding
is outside the clock. Run from the repository root with ``PYTHONPATH=.`` (the seeding is the
tests' helper).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any

import numpy as np

GOAL_PROPOSAL_S = 2.0
SESSIONS = 10
POPULATION_PATIENTS = 4


def _observations(prior: Any, rng: np.random.Generator, patient: str, n_sessions: int) -> list:
    from nmes.bayes import RunObservation
    from nmes.tuning import DEFAULT_BOX

    gains = DEFAULT_BOX.sample(rng, 2 * n_sessions)
    pred = prior(gains)
    noise = np.exp(rng.normal(0.0, 0.2, gains.shape[0]))
    return [RunObservation(tuple(map(float, g)), k // 2,  # type: ignore[arg-type]
                           float(np.nan_to_num(r, nan=90.0) * e), max(float(b), 0.5),
                           min(float(s), 0.3), patient, "tuned" if k % 2 == 0 else "empirical")
            for k, (g, r, b, s, e) in enumerate(zip(gains, pred.rmse_deg,
                                                    pred.in_band_fraction,
                                                    pred.pw_saturation_fraction, noise,
                                                    strict=True))]


PLATFORM_POPULATION = 2
IGA_CANDIDATES = 30


def _platform(narx: Any, repeats: int) -> dict[str, Any]:
    """The worker's proposal step on a seeded database (module notes)."""
    import tempfile
    from pathlib import Path

    from alembic import command
    from alembic.config import Config
    from sqlalchemy import select

    from backend.db import make_engine, make_sessionmaker
    from backend.models import TherapySession
    from backend.services import evidence
    from nmes.bayes.platform import session_proposal
    from nmes.tuning import DEFAULT_BOX

    try:
        from tests.integration import seeding
    except ModuleNotFoundError:
        raise SystemExit("nmes bench bayes --platform seeds through tests.integration.seeding: "
                         "run it from the repository root with PYTHONPATH=.") from None
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="nmes-bench-bayes-") as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.sqlite3'}"
        cfg = Config(str(root / "alembic.ini"))
        cfg.set_main_option("script_location", str(root / "migrations"))
        cfg.set_main_option("sqlalchemy.url", url)
        command.upgrade(cfg, "head")
        engine = make_engine(url)
        factory = make_sessionmaker(engine)
        seeding.CONTROLLED_S = 60.0  # the clinic's run length
        seed_s = time.perf_counter()
        with factory() as db:
            clinic = seeding.seed_clinic(db, "Bench clinic")
            for j in range(PLATFORM_POPULATION):
                seeding.patient_with_history(db, clinic, f"M{j}", n_sessions=SESSIONS,
                                             seed=10 + j)
            history = seeding.patient_with_history(db, clinic, "B1", n_sessions=SESSIONS)
            db.commit()
        seed_s = time.perf_counter() - seed_s
        with factory() as db:
            last = db.scalar(select(TherapySession).where(
                TherapySession.patient_id == history.patient_id)
                .order_by(TherapySession.number.desc()).limit(1))
            assert last is not None and last.rho_min_us is not None
            assert last.pw_upper_us is not None
            b = evidence.evidence_params(db, session=last, target="next")
            pw0, upper = float(last.rho_min_us), float(last.pw_upper_us)
        rng = np.random.default_rng(1)
        cands = DEFAULT_BOX.sample(rng, IGA_CANDIDATES)
        times, cpu, last_props = [], [], {}
        for r in range(repeats):
            start, start_cpu = time.perf_counter(), time.process_time()
            with factory() as db:
                own, population = evidence.load_evidence(
                    db, patient_id=history.patient_id, own_ids=b["own_run_ids"],
                    population_ids=b["population_run_ids"])
            for reference in ("sine", "step"):
                last_props[reference] = session_proposal(
                    narx, reference=reference, condition="healthy", pw0_us=pw0,
                    pw_upper_us=upper, session_index=int(b["session_index"]), own=own,
                    population=population, model_candidates=cands, seed=r)
            times.append(time.perf_counter() - start)
            cpu.append(time.process_time() - start_cpu)
        load = os.getloadavg()[0]
        engine.dispose()
    return {
        "platform_load_average_1min": round(load, 1),
        "platform_s": round(statistics.median(times), 3),
        "platform_cpu_s": round(statistics.median(cpu), 3),
        "platform_seed_s": round(seed_s, 1),
        "platform_evidence": {k: {"own_runs": p.own_runs, "own_ignored": p.own_ignored,
                                  "population_runs": p.population_runs, "status": p.status}
                              for k, p in last_props.items()},
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Median time of one session's proposals (both references) for a 10-session patient."""
    from nmes.bayes import model_prior, propose
    from nmes.pipeline import HistoryRun, train_session_model
    from nmes.protocols import session_pw_upper_us
    from nmes.simulation import warm_up
    from nmes_cli.bench_tuning import _session_data

    repeats = max(1, int(getattr(args, "repeats", 5)))
    warm_up()
    rho, first_recs, _later = _session_data(seed=0)
    narx = train_session_model([HistoryRun(r, "identification") for r in first_recs],
                               seed=0).narx  # the pipeline's ensemble (4 members)
    rng = np.random.default_rng(0)
    setup = {}
    for reference in ("sine", "step"):
        prior = model_prior(narx, reference, "healthy", pw0_us=rho.rho_min_us,
                            pw_upper_us=session_pw_upper_us(rho.rho_max_us))
        own = _observations(prior, rng, "", SESSIONS)
        population = [o for j in range(POPULATION_PATIENTS)
                      for o in _observations(prior, rng, f"P{j}", SESSIONS)]
        setup[reference] = (prior, own, population)
    times, cpu, last = [], [], {}
    for r in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        for reference, (prior, own, population) in setup.items():
            last[reference] = propose(own, prior, session_index=SESSIONS, population=population,
                                      seed=r)
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    proposal_s = statistics.median(times)
    platform = _platform(narx, repeats) if getattr(args, "platform", False) else {}
    return {
        **platform,
        "proposal_s": round(proposal_s, 3),
        "proposal_cpu_s": round(statistics.median(cpu), 3),
        "load_average_1min": round(os.getloadavg()[0], 1),
        "own_runs_per_reference": 2 * SESSIONS,
        "population_runs_per_reference": 2 * SESSIONS * POPULATION_PATIENTS,
        "candidates_per_reference": {k: p.candidates for k, p in last.items()},
        "safe_candidates_per_reference": {k: p.safe_candidates for k, p in last.items()},
        "goal_proposal_s": GOAL_PROPOSAL_S,
        "repeats": repeats,
    }
