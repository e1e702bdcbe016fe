"""Write the study's outputs: ``study.json``, ``tables.md``, ``report.html`` and one HTML page
per subject with the simulated-vs-real response of every controlled run."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import plotly.graph_objects as go

from nmes.recordings import Recording
from nmes.report import (
    Section,
    learning_curve_figure,
    rmse_bar_figure,
    run_figure,
    table_html,
    write_html_report,
)
from nmes.study import tables
from nmes.study.session import REFERENCES, RunOutcome, SessionOutcome
from nmes.study.tables import Summary

PLOT_EVERY = 4
"""Controlled runs are plotted every 4th sample (0.02 s, the model's rate) to keep pages small."""


def _section_tables(sessions: Sequence[Summary]) -> list[tuple[str, str, list[str],
                                                             list[list[str]]]]:
    """(key, title, header, rows) of every table, in the order of the paper."""
    head = tables.headline(sessions)
    return [
        ("yardstick", "The yardstick: tuned vs the empirical set and the baselines, paired "
         "on twins of the plant (geometric mean ratio of RMSE, bootstrap 95 % CI)",
         tables.YARDSTICK_HEADER, tables.yardstick_rows(head)),
        ("pairs", "Paired runs (every session; NC counted with its whole-run RMSE)",
         tables.PAIRS_HEADER, tables.pairs_rows(head)),
        ("headline", "Mean RMSE over all real runs (not paired)",
         tables.HEADLINE_HEADER, tables.headline_rows(head)),
        ("by_session", "Learning curve: mean RMSE per session number",
         tables.BY_SESSION_HEADER, tables.by_session_rows(head)),
        ("sine", "Sine reference (paper's Table 2)",
         tables.tracking_header("sine"), tables.tracking_rows(sessions, "sine")),
        ("step", "Step reference (paper's Table 3)",
         tables.tracking_header("step"), tables.tracking_rows(sessions, "step")),
        ("identification", "Identification (paper's Table 4, plus free run)",
         tables.IDENTIFICATION_HEADER, tables.identification_rows(sessions)),
        ("gains", "Gains per session (paper's Table A.5)",
         tables.GAINS_HEADER, tables.gains_rows(sessions)),
        ("comparison", "Past-data model vs current-session model (the paper's future work)",
         tables.COMPARISON_HEADER, tables.comparison_rows(sessions)),
    ] + ([("oracle", "Diagnostic: the plant-IGA (the first-session IGA on the plant itself, "
           "in the trust region; not a ceiling)",
           tables.ORACLE_HEADER, tables.oracle_rows(sessions))]
         if any(s.get("plant_oracle") for s in sessions) else [])


NOTES = """\
The yardstick (docs/study.md): just before each real tuned run the plant is copied; the
session's empirical set, the best empirical set so far (a), the incumbent (b) and the fixed
population set (c) run on such twins, so each pair starts from one plant state. Ratios are
exp(mean log(tuned / other)) over the sessions with a seeded bootstrap 95 % interval; an NC run
counts with its RMSE over the whole run. The ceiling (--oracle) is the best on twins of the
tuned gains, the incumbent, the tuner's candidates and a CMA-ES search in SPEC 5's box.
Proposed = IGA-tuned gains (the top-ranked candidate). RMSE over the whole run, NC when the leg
never came within 5 deg of the reference; TEC by the strict rule of SPEC 6. Avg. (std) over the
sessions with a value, population std; (*) when one session has a value. Identification: Corr.
(PW vs angle), R2 and MSE one step ahead on the model's training data ("fit"); held out = the
session's two tuned runs, recorded after the model was trained. Comparison: free-run RMSE on
those tuned runs, and the tracking RMSE of each model's tuned gains (the current-only gains on
an exact copy of the knee just before the real tuned run)."""


def tables_markdown(sessions: Sequence[Summary], meta: dict[str, Any]) -> str:
    """All tables of the study as one Markdown document."""
    parts = [f"# In-silico study: {meta.get('title', 'virtual cohort')}", "",
             f"Command: `{meta.get('command', 'nmes study')}`", "", NOTES, ""]
    for _key, title, header, rows in _section_tables(sessions):
        parts += [f"## {title}", "", tables.markdown_table(header, rows) if rows else "(none)", ""]
    return "\n".join(parts)


def _bar_figure(sessions: Sequence[Summary], reference: str) -> go.Figure:
    labels = [f"{s['subject']} {s['label']}" for s in sessions]
    emp = [tables.metric(s, reference, "empirical", "rmse_deg") for s in sessions]
    tun = [tables.metric(s, reference, "tuned", "rmse_deg") for s in sessions]
    fig = rmse_bar_figure(labels, emp, tun, title=f"RMSE per session, {reference} reference")
    # As in the paper's bar plots, a run the leg never tracked is marked "NC".
    for label, e, t in zip(labels, emp, tun, strict=True):
        for value, shift in ((e, -0.2), (t, 0.2)):
            if value is None:
                fig.add_annotation(x=label, y=0, text="NC", showarrow=False, yshift=10,
                                   xshift=shift * 40)
    return fig


def _learning_curve(headline: dict[str, dict[str, Any]], reference: str) -> go.Figure:
    """Mean RMSE per session number of the tuned, empirical and plant-tuned gains."""
    rows = headline[reference]["by_session"]
    curves = {f"{name} gains": [r[key]["mean_rmse_deg"] if key in r else None for r in rows]
              for key, name in (("tuned", "tuned"), ("empirical", "empirical"),
                                ("plant_oracle", "plant-tuned"))
              if any(key in r for r in rows)}
    return learning_curve_figure([r["session"] for r in rows], curves,
                                 title=f"Learning curve, {reference} reference")


def _plot_copy(rec: Recording) -> Recording:
    sl = slice(None, None, PLOT_EVERY)
    return Recording(rec.t_s[sl], np.round(rec.ref_deg[sl], 2), np.round(rec.angle_deg[sl], 2),
                     rec.pw_us[sl], name=rec.name)


def _run_figure(run: RunOutcome, title: str) -> go.Figure:
    sim = np.round(run.simulated_angle_deg[::PLOT_EVERY], 2)
    m = run.metrics
    rmse = "NC" if m.rmse_deg is None else f"{m.rmse_deg:.2f} deg"
    return run_figure(_plot_copy(run.recording),
                      f"{title}: RMSE real {rmse}, model {run.simulated_rmse_deg:.2f} deg",
                      simulated_angle_deg=sim.tolist())


def subject_sections(outcomes: Sequence[SessionOutcome]) -> list[Section]:
    """One section per session: every controlled run, recorded vs the model's simulation."""
    sections = []
    for o in outcomes:
        figs = [_run_figure(r, f"{r.reference}, {r.gain_set} gains "
                               f"({tables.fmt_gains(tables.gains_dict(r.gains))})")
                for r in o.runs]
        if o.comparison is not None:
            figs += [_run_figure(o.comparison.runs[ref], f"{ref}, current-only model's gains "
                                                         "(counterfactual run)")
                     for ref in REFERENCES if ref in o.comparison.runs]
        if o.oracle is not None:
            figs += [_run_figure(o.oracle[ref], f"{ref}, gains tuned on the plant itself "
                                                "(diagnostic run)")
                     for ref in REFERENCES if ref in o.oracle]
        ident = o.model.report
        fr = "-" if ident is None else f"{ident.free_run['rmse_deg']:.2f} deg"
        body = (f"<p>rho_min {o.rho.rho_min_us:.0f} us, rho_max {o.rho.rho_max_us:.0f} us, "
                f"upper bound {o.pw_upper_us:.0f} us; model trained on "
                f"{len(o.model.recording_ids)} run(s), free-run RMSE on this session's tuned "
                f"runs {fr}.</p>")
        sections.append(Section(f"{o.subject} session {o.label}", body, tuple(figs)))
    return sections


def _json_default(x: Any) -> Any:
    if isinstance(x, np.integer | np.floating):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def write_study(results: dict[str, list[SessionOutcome]], out_dir: str | Path,
                meta: dict[str, Any]) -> dict[str, Path]:
    """Write every output of the study into ``out_dir``; return the paths by kind.

    Parameters
    ----------
    results : sessions per subject, in cohort order.
    out_dir : folder, created if needed.
    meta : run information stored in ``study.json`` (seed, cohort, command, timing).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sessions = [tables.session_summary(o) for outs in results.values() for o in outs]
    headline = tables.headline(sessions)
    doc = {"meta": meta, "headline": headline, "sessions": sessions}
    paths = {"json": out / "study.json", "markdown": out / "tables.md"}
    paths["json"].write_text(json.dumps(doc, indent=1, default=_json_default), encoding="utf-8")
    paths["markdown"].write_text(tables_markdown(sessions, meta), encoding="utf-8")
    main_sections = [Section(title, table_html(header, rows) if rows else "<p>(none)</p>")
                     for _k, title, header, rows in _section_tables(sessions)]
    main_sections.insert(1, Section("RMSE per session", f"<p>{NOTES}</p>",
                                    tuple(_bar_figure(sessions, ref) for ref in REFERENCES)))
    main_sections.insert(2, Section(
        "Learning curve", "<p>Mean RMSE per session number over the subjects that had it.</p>",
        tuple(_learning_curve(headline, ref) for ref in REFERENCES)))
    links = "".join(f"<li><a href='subject-{name}.html'>{name}</a></li>" for name in results)
    main_sections.append(Section("Simulated vs real response, per subject", f"<ul>{links}</ul>"))
    paths["html"] = write_html_report(out / "report.html", meta.get("title", "In-silico study"),
                                      main_sections)
    for name, outs in results.items():
        paths[f"subject-{name}"] = write_html_report(
            out / f"subject-{name}.html", f"{name}: simulated vs real response per session",
            subject_sections(outs))
    return paths
