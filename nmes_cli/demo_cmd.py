"""``nmes demo``: a complete simulated first session of a virtual patient, with an HTML report.

Rho tests, the identification run, then controlled runs of both references with the paper's
empirical gains of session 1 and the gains the paper's IGA found for P1 (SCI) or H1 (healthy),
each run separated by the paper's 3 min rest. Prints the metrics as it goes and writes a
self-contained plotly report.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from nmes.control import RiseController
from nmes.metrics import RunMetrics, run_metrics
from nmes.plant import THETA_MAX_DEG, THETA_MIN_DEG, VirtualKnee
from nmes.protocols import ControlledRun, IdentificationRun, execute, run_rho_tests
from nmes.recordings import Recording
from nmes.report import Section, rho_figure, run_figure, table_html, write_html_report

PAPER_EMPIRICAL_SESSION_1 = (1.0, 2.0, 30.0, 5.0)
# The paper's tuned gains (Table A.5): P1 session i and H1 session v, per reference.
PAPER_TUNED = {
    "sci": {"sine": (2.61, 3.34, 48.94, 1.78), "step": (2.72, 3.57, 47.12, 1.54)},
    "healthy": {"sine": (3.07, 4.37, 21.73, 1.56), "step": (2.61, 3.54, 39.5, 1.3)},
}
REST_BETWEEN_RUNS_S = 180.0


def register(sub: Any) -> None:
    """Add the ``demo`` subcommand."""
    p = sub.add_parser("demo", help="simulate a complete session of a virtual patient")
    p.add_argument("--condition", choices=["healthy", "sci"], default="sci")
    p.add_argument("--seed", type=int, default=1, help="which virtual individual")
    p.add_argument("--out", default="reports/demo.html", help="HTML report path")
    p.set_defaults(func=run)


def clinician_upper_bound_us(rho_max_us: float) -> float:
    """The upper bound a clinician would choose: some headroom above rho_max, at most 400 us."""
    return float(min(round(rho_max_us * 1.15 + 20.0), 400.0))


def _controlled(knee: VirtualKnee, gains: tuple[float, ...], reference: str, condition: str,
                pw0_us: float, pw_upper_us: float, name: str) -> tuple[Recording, RunMetrics]:
    controller = RiseController(*gains, pw0_us=pw0_us, pw_upper_us=pw_upper_us)
    rec = execute(ControlledRun(controller, reference, condition), knee, name=name)
    knee.rest(REST_BETWEEN_RUNS_S)
    return rec, run_metrics(reference, rec.t_s, rec.ref_deg, rec.angle_deg)


def _fmt(value: float | None, unit: str) -> str:
    return "NC" if value is None else f"{value:.2f} {unit}"


def run(args: argparse.Namespace) -> int:
    """Simulate the session and write the report."""
    started = time.perf_counter()
    condition = args.condition
    knee = VirtualKnee.from_preset(condition, args.seed)
    print(f"Virtual {condition} patient, seed {args.seed}")

    rho, rho_runs = run_rho_tests(knee, condition)
    pw_upper_us = clinician_upper_bound_us(rho.rho_max_us)
    print(f"rho tests: {len(rho_runs)} steps of 4 s -> {rho.advice} "
          f"Upper bound chosen: {pw_upper_us:.0f} us")

    ident = execute(IdentificationRun(rho.rho_min_us, rho.rho_max_us, condition, args.seed),
                    knee, name="identification")
    knee.rest(REST_BETWEEN_RUNS_S)
    print(f"identification run: {ident.duration_s:.0f} s, {len(ident)} samples at "
          f"{ident.ts_s * 1000:.0f} ms")

    rows: list[list[object]] = []
    figures = []
    for reference in ("sine", "step"):
        for label, gains in (("empirical", PAPER_EMPIRICAL_SESSION_1),
                             ("paper's tuned", PAPER_TUNED[condition][reference])):
            rec, m = _controlled(knee, gains, reference, condition, rho.rho_min_us, pw_upper_us,
                                 name=f"{reference}_{label}")
            op = "-" if m.avstd_op_deg is None else "{:.2f} ({:.2f}) deg".format(*m.avstd_op_deg)
            print(f"{reference:4s} {label:14s} gains {gains}: RMSE {_fmt(m.rmse_deg, 'deg')}, "
                  f"TEC {_fmt(m.tec_s, 's')}, AvStd OP {op}")
            rows.append([reference, label, "; ".join(f"{g:g}" for g in gains),
                         _fmt(m.rmse_deg, "deg"), _fmt(m.tec_s, "s"), op])
            figures.append(run_figure(rec, f"{reference}, {label} gains"))

    sections = [
        Section("rho tests", f"<p>{rho.advice} Upper bound chosen: {pw_upper_us:.0f} us.</p>",
                (rho_figure(rho.points, rho.rho_min_us, rho.rho_max_us,
                            theta_min_deg=THETA_MIN_DEG,
                            theta_max_deg=THETA_MAX_DEG[condition]),)),
        Section("identification run", "", (run_figure(ident, "identification excitation",
                                                              show_reference=False),)),
        Section("controlled runs", table_html(
            ["reference", "gains", "alpha1; alpha2; ks; beta", "RMSE", "TEC", "AvStd OP"], rows),
            tuple(figures)),
    ]
    out = write_html_report(Path(args.out), f"Simulated session: virtual {condition} patient "
                                             f"(seed {args.seed})", sections)
    print(f"report: {out.resolve()}  ({time.perf_counter() - started:.1f} s)")
    return 0
