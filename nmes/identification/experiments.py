"""Measurements behind the choice of the ``default`` configuration (docs/identification.md).

Two experiments, each a function returning rows and a command-line entry point:

- **rotations**: on the study's recordings, per subject, train on three runs and test the free
  run on the fourth (every rotation).
- **knee**: on virtual knees, train on a simulated first session's data (identification run,
  optionally the rho tests), then use the model as the tuner does: simulate the closed loop
  for the paper's tuned and empirical gains, compare with what the knee really does with them,
  tune with the IGA on the model and run the tuned gains on the knee.

- **static**: the angle after 5 s of constant PW, model vs knee (healthy knee 0), PW 0 to the
  upper bound: how the model extrapolates outside the identification run's PW range.
- **closed-loop**: on the study's recordings, each controlled run's RMSE predicted from its
  gains by the pipeline's models trained on the subject's other runs (``nmes identify`` +
  ``nmes simulate``), beside the recorded RMSE (docs/tuning.md).

Run ``python -m nmes.identification.experiments rotations|knee|static|closed-loop --config NAME
[--set k=v ...]``;
``--set`` overrides fields of the configuration (e.g. ``--set time_input=true``).
This module is not imported by ``nmes.identification``: it pulls in the plant, the protocols
and the tuner.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nmes import paper
from nmes.control import RiseController
from nmes.identification import IdentificationConfig, evaluate, resolve_config, train
from nmes.metrics import rmse_deg
from nmes.plant import VirtualKnee
from nmes.protocols import ControlledRun, IdentificationRun, execute, run_rho_tests
from nmes.recordings import Recording, read_csv
from nmes.simulation import result_cost, simulate_closed_loop, transient_s_of
from nmes.tuning import DEFAULT_BOX, tune_iga

PAPER_TUNED_GAINS = paper.PAPER_TUNED_GAINS["sci"]["sine"]
"""A tuned gain set of the paper (alpha1, alpha2, ks, beta): P1's sine gains."""
EMPIRICAL_GAINS = paper.empirical_gains(1)
KNEES = (("healthy", 0), ("healthy", 1), ("sci", 0), ("sci", 1))
RECORDINGS_DIR = Path(os.environ.get(
    "NMES_RECORDINGS_DIR",
    Path(__file__).resolve().parents[3] / "shared" / "data" / "eaai2021-recordings"))
"""The study's recordings: next to the checkout, or ``NMES_RECORDINGS_DIR`` (as the tests)."""
REST_S = 60.0


def rotation_rows(config: IdentificationConfig, recordings_dir: Path = RECORDINGS_DIR,
                  seed: int = 0) -> list[dict[str, Any]]:
    """Free-run RMSE of ``config`` on every rotation of the study's recordings."""
    rows = []
    for subject in ("P1", "H1"):
        recs = [read_csv(p) for p in sorted(recordings_dir.glob(f"{subject}_*.csv"))]
        for i, test in enumerate(recs):
            start = time.perf_counter()
            model = train([r for j, r in enumerate(recs) if j != i], config, seed=seed,
                          holdout=[test])
            assert model.report is not None
            rows.append({"test": test.name, "free_run_rmse_deg": model.report.free_run["rmse_deg"],
                         "angle_std_deg": model.report.per_recording[0]["angle_std_deg"],
                         "train_s": time.perf_counter() - start})
    return rows


@dataclasses.dataclass
class FirstSession:
    """A virtual knee after its rho tests and identification run, and the session's bounds."""

    knee: VirtualKnee
    condition: str
    rho_min_us: float
    pw_upper_us: float
    identification: Recording
    rho_tests: list[Recording]


def first_session(condition: str, seed: int) -> FirstSession:
    """Rho tests and the identification run of a virtual knee (as ``nmes.study`` does)."""
    from nmes.protocols import session_pw_upper_us

    knee = VirtualKnee.from_preset(condition, seed)
    rho, rho_recs = run_rho_tests(knee, condition)
    knee.rest(REST_S)
    ident = execute(IdentificationRun(rho.rho_min_us, rho.rho_max_us, condition, seed), knee,
                    name=f"{condition}{seed}-identification")
    knee.rest(REST_S)
    return FirstSession(knee, condition, rho.rho_min_us,
                        session_pw_upper_us(rho.rho_max_us), ident, rho_recs)


def real_run(session: FirstSession, gains: Sequence[float], reference: str) -> Recording:
    """A controlled run with ``gains`` on a copy of the session's knee (same state each time)."""
    ctrl = RiseController(*gains, pw0_us=session.rho_min_us, pw_upper_us=session.pw_upper_us)
    return execute(ControlledRun(ctrl, reference, session.condition),
                   copy.deepcopy(session.knee))


def knee_rows(config: IdentificationConfig, *, with_rho_tests: bool = False,
              seed: int = 0, random_gain_sets: int = 64) -> list[dict[str, Any]]:
    """Closed-loop use of a first-session model on each knee of :data:`KNEES`."""
    rows = []
    rng = np.random.default_rng(seed)
    lo, hi = np.array(DEFAULT_BOX.lower), np.array(DEFAULT_BOX.upper)
    random_gains = lo + (hi - lo) * rng.uniform(size=(random_gain_sets, 4))
    for condition, knee_seed in KNEES:
        s = first_session(condition, knee_seed)
        data = [*s.rho_tests, s.identification] if with_rho_tests else [s.identification]
        start = time.perf_counter()
        model = train(data, config, seed=seed)
        train_s = time.perf_counter() - start
        for reference in ("sine", "step"):
            row: dict[str, Any] = {"knee": f"{condition} {knee_seed}", "reference": reference,
                                   "train_s": train_s}
            kw: dict[str, Any] = {"pw0_us": s.rho_min_us, "pw_upper_us": s.pw_upper_us}
            for label, gains in (("paper", PAPER_TUNED_GAINS), ("empirical", EMPIRICAL_GAINS)):
                sim = simulate_closed_loop(model.narx, gains, reference, condition, **kw)
                cost = result_cost(sim, transient_s_of(reference))
                real = real_run(s, gains, reference)
                row[f"{label}_sim"] = ("unstable" if cost.unstable[0] else
                                       "NC" if not cost.tracking[0] else "ok")
                row[f"{label}_sim_vs_real_deg"] = rmse_deg(real.angle_deg, sim.angle_deg[0])
                row[f"{label}_real_rmse_deg"] = rmse_deg(real.ref_deg, real.angle_deg)
            sims = simulate_closed_loop(model.narx, random_gains, reference, condition, fast=True,
                                        **kw)
            cost = result_cost(sims, transient_s_of(reference))
            row["random_bad_fraction"] = float(np.mean(cost.unstable | ~cost.tracking))
            start = time.perf_counter()
            tuned = tune_iga(model.narx, reference, condition, preset="first-session", seed=seed,
                             **kw)
            row["iga_s"] = time.perf_counter() - start
            best = tuned.best
            real = real_run(s, best.gains.as_tuple(), reference)
            row["iga_gains"] = [round(g, 3) for g in best.gains.as_tuple()]
            row["iga_real_rmse_deg"] = rmse_deg(real.ref_deg, real.angle_deg)
            row["iga_sim_vs_real_deg"] = rmse_deg(real.angle_deg, best.angle_deg)
            rows.append(row)
        # the model's own free run on the session's identification data (a sanity check)
        rows[-1]["fit_free_run_rmse_deg"] = evaluate(model, data, [s.identification]
                                                     ).free_run["rmse_deg"]
    return rows


def static_map_rows(config: IdentificationConfig, condition: str = "healthy", knee_seed: int = 0,
                    seed: int = 0, pw_step_us: float = 20.0) -> list[dict[str, Any]]:
    """Angle after 5 s of constant PW from rest: the model's free run vs the knee's step test.

    The model is trained on the identification run of :func:`first_session`; PW goes from 0 to
    the session's upper bound.
    """
    from nmes.protocols import StepTest, angle_reached_deg

    s = first_session(condition, knee_seed)
    narx = train([s.identification], config, seed=seed).narx
    n = round(5.0 / narx.ts_s)
    rows = []
    for pw in np.arange(0.0, s.pw_upper_us + 1e-9, pw_step_us):
        sim = narx.free_run(np.full(n, pw), np.zeros(config.max_lag))
        step = execute(StepTest(float(pw), duration_s=5.0), copy.deepcopy(s.knee))
        rows.append({"pw_us": float(pw), "model_deg": float(sim[-1]),
                     "knee_deg": angle_reached_deg(step)})
    return rows


def closed_loop_rows(config: IdentificationConfig, recordings_dir: Path = RECORDINGS_DIR,
                     seed: int = 0) -> list[dict[str, Any]]:
    """Predicted vs recorded RMSE of every controlled run of the study's recordings.

    For each run, the pipeline's ensemble (:func:`nmes.pipeline.train_session_model`) is
    trained on the subject's three other runs and simulates the run's gains in closed loop
    (:func:`nmes.tuning.simulate_gains`, as ``nmes simulate``) with PW0 = the run's first PW,
    the bound = its largest PW and its duration.
    """
    from nmes.identification.ensemble import ENSEMBLE_MEMBERS, supports_ensemble
    from nmes.pipeline import HistoryRun, train_session_model
    from nmes.tuning import SPEC_BOX, simulate_gains

    index = {e["file"]: e for e in json.loads((recordings_dir / "index.json").read_text())}
    members = ENSEMBLE_MEMBERS if supports_ensemble(config) else 1
    rows = []
    for subject, condition in (("P1", "sci"), ("H1", "healthy")):
        files = sorted(recordings_dir.glob(f"{subject}_*.csv"))
        recs = [read_csv(p) for p in files]
        for i, (path, run) in enumerate(zip(files, recs, strict=True)):
            others = [HistoryRun(r, "identification", r.name)
                      for j, r in enumerate(recs) if j != i]
            ensemble = train_session_model(others, config=config, seed=seed, members=members)
            entry = index[path.name]
            sim = simulate_gains(ensemble.narx, entry["gains_alpha1_alpha2_ks_beta"],
                                 entry["trajectory"], condition, pw0_us=float(run.pw_us[0]),
                                 pw_upper_us=float(np.max(run.pw_us)),
                                 duration_s=round(run.duration_s, 2), box=SPEC_BOX)
            angle = sim.angle_deg[0]
            predicted = (rmse_deg(sim.ref_deg, angle) if np.all(np.isfinite(angle))
                         else float("nan"))
            rows.append({"run": run.name, "subject": subject, "reference": entry["trajectory"],
                         "gains": entry["tuning"], "recorded_rmse_deg": rmse_deg(
                             run.ref_deg, run.angle_deg),
                         "predicted_rmse_deg": predicted,
                         "spread_deg": float(np.nanmean(sim.angle_spread_deg[0]))})
    return rows


def closed_loop_order(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per subject and reference: do the predictions order the empirical and IGA runs as the
    recordings do (lower RMSE first)?"""
    out = []
    for subject in sorted({r["subject"] for r in rows}):
        for ref in ("sine", "step"):
            pair = {r["gains"]: r for r in rows if r["subject"] == subject
                    and r["reference"] == ref}
            emp, iga = pair["empirical"], pair["iga"]
            real = iga["recorded_rmse_deg"] < emp["recorded_rmse_deg"]
            pred = iga["predicted_rmse_deg"] < emp["predicted_rmse_deg"]
            out.append({"subject": subject, "reference": ref, "recorded_iga_better": real,
                        "predicted_iga_better": pred, "same_order": real == pred})
    return out


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def configured(name: str, overrides: Sequence[str]) -> IdentificationConfig:
    """``name`` from ``CONFIGS`` with ``key=value`` overrides (values parsed as JSON)."""
    cfg = resolve_config(name)
    changes = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set expects key=value, got {item!r}")
        changes[key] = _parse_value(value)
    return dataclasses.replace(cfg, **changes)


def _print_rows(rows: list[dict[str, Any]]) -> None:
    for row in rows:
        print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v)
                          for k, v in row.items()}))


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m nmes.identification.experiments")
    parser.add_argument("experiment", choices=("rotations", "knee", "static", "closed-loop"))
    parser.add_argument("--config", default="default")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--rho-tests", action="store_true",
                        help="knee: train on the rho tests as well as the identification run")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    cfg = configured(args.config, args.set)
    if args.experiment == "rotations":
        rows = rotation_rows(cfg, seed=args.seed)
        _print_rows(rows)
        rmse = [r["free_run_rmse_deg"] for r in rows]
        print(f"mean free-run RMSE {np.mean(rmse):.2f} deg")
    elif args.experiment == "static":
        _print_rows(static_map_rows(cfg, seed=args.seed))
    elif args.experiment == "closed-loop":
        rows = closed_loop_rows(cfg, seed=args.seed)
        _print_rows(rows)
        _print_rows(closed_loop_order(rows))
        gap = [abs(r["predicted_rmse_deg"] - r["recorded_rmse_deg"]) for r in rows]
        print(f"mean |predicted - recorded| RMSE {np.mean(gap):.2f} deg")
    else:
        rows = knee_rows(cfg, with_rho_tests=args.rho_tests, seed=args.seed)
        _print_rows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
