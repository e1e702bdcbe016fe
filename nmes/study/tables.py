"""The study's results as plain data (JSON-ready) and as the paper's tables in Markdown.

:func:`session_summary` turns a :class:`~nmes.study.session.SessionOutcome` into a dict of
numbers; every table is rendered from such dicts (so it can be rebuilt from ``study.json``).
Formatting follows the paper: "NC" where the leg never tracked; per subject with more than one
session, an "Avg. (std)" row over the sessions whose value is not NC, with the population
standard deviation (ddof = 0, which reproduces the paper's 8.62 (2.87) for H1); "(*)" instead
of a standard deviation when only one session has a value.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from nmes.bayes import proposal_preferred
from nmes.control import RiseGains
from nmes.study.prediction import trajectory_rmse_deg
from nmes.study.session import REFERENCES, RunOutcome, SessionOutcome
from nmes.study.yardstick import (
    STEP_SETTLED_AFTER_S,
    paired_ratio,
    reported_rmse_deg,
    rmse_after_deg,
)
from nmes.tuning import GAIN_NAMES

Summary = dict[str, Any]


def _num(x: float | None) -> float | None:
    """A finite float, or None (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def gains_dict(gains: RiseGains) -> dict[str, float]:
    """``{alpha1, alpha2, ks, beta}`` of a gain set."""
    return dict(zip(GAIN_NAMES, gains.as_tuple(), strict=True))


def run_summary(run: RunOutcome) -> Summary:
    """Metrics of one controlled run, plus the model's simulated RMSE and how far the model's
    closed-loop simulation was from the recorded run (trajectory RMSE, and the difference of
    the two tracking RMSEs)."""
    m = run.metrics
    rec = run.recording
    real_rmse = reported_rmse_deg(rec)
    settled = (rmse_after_deg(rec) if run.reference == "step"
               and rec.t_s[-1] - rec.t_s[0] >= STEP_SETTLED_AFTER_S else None)
    return {
        "rmse_reported_deg": real_rmse, "nc": m.rmse_deg is None,
        "rmse_after_5s_deg": _num(settled),
        "sim_vs_real_rmse_deg": _num(trajectory_rmse_deg(run.simulated_angle_deg,
                                                         rec.angle_deg)),
        "abs_rmse_error_deg": _num(abs(run.simulated_rmse_deg - real_rmse)),
        "gains": gains_dict(run.gains), "order": run.order, "rmse_deg": _num(m.rmse_deg),
        "tec_s": _num(m.tec_s),
        "avstd_op_deg": list(m.avstd_op_deg) if m.avstd_op_deg is not None else None,
        "duration_s": m.duration_s, "simulated_rmse_deg": _num(run.simulated_rmse_deg),
        "recording": run.recording.name,
    }


def _report_summary(report: Any) -> Summary:
    if report is None:
        return {}
    return {"one_step_r2": _num(report.one_step["r2"]),
            "one_step_mse": _num(report.one_step["mse"]),
            "free_run_r2": _num(report.free_run["r2"]),
            "free_run_rmse_deg": _num(report.free_run["rmse_deg"]),
            "persistence_rmse_deg": _num(report.persistence["rmse_deg"])}


def session_summary(outcome: SessionOutcome) -> Summary:
    """JSON-ready numbers of one session (what the tables and the headline are built from)."""
    o = outcome
    runs: dict[str, dict[str, Summary]] = {ref: {} for ref in REFERENCES}
    for r in o.runs:
        runs[r.reference][r.gain_set] = run_summary(r)
    report = o.model.report
    comparison = None
    if o.comparison is not None:
        c = o.comparison
        comparison = {
            "held_out": _report_summary(c.model.report),
            "training_recordings": list(c.model.recording_ids),
            "gains": {ref: gains_dict(g) for ref, g in c.gains.items()},
            "runs": {ref: run_summary(r) for ref, r in c.runs.items()},
        }
    return {
        "subject": o.subject, "condition": o.condition, "session": o.session_index + 1,
        "label": o.label, "days_since_previous": o.days_since_previous,
        "rho_min_us": o.rho.rho_min_us, "rho_max_us": o.rho.rho_max_us,
        "pw_upper_us": o.pw_upper_us, "near_limit": o.rho.near_limit,
        "individual_seed": o.individual_seed,
        "run_order": [[r.reference, r.gain_set] for r in sorted(o.runs, key=lambda r: r.order)],
        "empirical_gains": gains_dict(o.empirical),
        "tuned_gains": {ref: gains_dict(g) for ref, g in o.tuned_gains.items()},
        "runs": runs,
        "identification": {
            "config": o.model.config.name, "train_s": o.model.train_s,
            "training_recordings": list(o.model.recording_ids),
            "corr_pw_angle": _num(o.fit_report.corr_pw_angle),
            "fit": _report_summary(o.fit_report),
            "held_out": _report_summary(report),
        },
        "tuning": {ref: {"preset": t.settings.get("preset"), "evaluations": t.evaluations,
                         "best_cost": _num(t.best.cost), "elapsed_s": t.elapsed_s,
                         "candidates": [{"gains": gains_dict(c.gains), "cost": _num(c.cost)}
                                        for c in t.candidates],
                         # the best run so far and whether it stayed first (keep_incumbent)
                         "incumbent": t.settings.get("incumbent")}
                   for ref, t in o.tuning.items()},
        "current_only": comparison,
        "plant_oracle": (None if o.oracle is None
                         else {ref: run_summary(r) for ref, r in o.oracle.items()}),
        "ranking": (None if o.ranking is None
                    else {ref: r.to_dict() for ref, r in o.ranking.items()}),
        "twins": {ref: {name: run_summary(r) for name, r in runs_.items()}
                  for ref, runs_ in o.twins.items()},
        "ceiling": (None if o.ceiling is None
                    else {ref: {**c.to_dict(), "run": run_summary(o.ceiling_runs[ref])}
                          for ref, c in o.ceiling.items()}),
        "bayes_proposals": {ref: {**p.to_dict(), "run": proposal_preferred(p)}
                            for ref, p in o.proposals.items()},
        "elapsed_s": o.elapsed_s,
    }


# --- formatting ------------------------------------------------------------------------------

def fmt(x: float | None, decimals: int = 3) -> str:
    """A value with ``decimals`` decimals, or "NC"."""
    return "NC" if x is None else f"{x:.{decimals}f}"


def fmt_mean_std(values: Iterable[float | None], decimals: int = 2) -> str:
    """The paper's "mean (std)" over the non-NC values; "v (*)" for one value; "NC" for none."""
    vals = [float(v) for v in values if v is not None]
    if not vals:
        return "NC"
    if len(vals) == 1:
        return f"{vals[0]:.{decimals}f} (*)"
    return f"{np.mean(vals):.{decimals}f} ({np.std(vals):.{decimals}f})"


def fmt_gains(g: dict[str, float]) -> str:
    """"a1; a2; ks; beta" with two decimals, as in the paper's Table A.5."""
    return "; ".join(f"{g[n]:.2f}" for n in GAIN_NAMES)


def fmt_avstd(x: Sequence[float] | None) -> str:
    """AvStd OP as "mean (std)" in deg, or "NC"."""
    return "NC" if x is None else f"{x[0]:.2f} ({x[1]:.2f})"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub-flavoured Markdown table."""
    lines = ["| " + " | ".join(str(h) for h in header) + " |",
             "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _by_subject(sessions: Sequence[Summary]) -> list[tuple[str, list[Summary]]]:
    groups: dict[str, list[Summary]] = {}
    for s in sessions:
        groups.setdefault(s["subject"], []).append(s)
    return [(name, sorted(g, key=lambda s: s["session"])) for name, g in groups.items()]


def metric(s: Summary, reference: str, gain_set: str, key: str) -> Any:
    """One metric of a session summary's run (None if NC or the run is missing)."""
    run = s["runs"].get(reference, {}).get(gain_set)
    return None if run is None else run.get(key)


# --- the paper's tables ----------------------------------------------------------------------

def tracking_rows(sessions: Sequence[Summary], reference: str) -> list[list[str]]:
    """Rows of Table 2 (sine) or 3 (step): per session, empirical then tuned (proposed)."""
    rows: list[list[str]] = []
    step = reference == "step"
    for name, group in _by_subject(sessions):
        for s in group:
            row = [name, s["label"]]
            for gain_set in ("empirical", "tuned"):
                row += [fmt(metric(s, reference, gain_set, "rmse_deg")),
                        fmt(metric(s, reference, gain_set, "tec_s"), 0)]
                if step:
                    row.append(fmt_avstd(metric(s, reference, gain_set, "avstd_op_deg")))
            rows.append(row)
        if len(group) > 1:
            avg = [name, "Avg. (std)"]
            for gain_set in ("empirical", "tuned"):
                avg += [fmt_mean_std(metric(s, reference, gain_set, "rmse_deg") for s in group),
                        fmt_mean_std((metric(s, reference, gain_set, "tec_s") for s in group),
                                     0)]
                if step:
                    avg.append("-")
            rows.append(avg)
    return rows


def tracking_header(reference: str) -> list[str]:
    """Header of the sine or step table."""
    cols = ["RMSE (deg)", "TEC (s)"] + (["AvStd OP (deg)"] if reference == "step" else [])
    return (["Ind.", "Sess."] + [f"Empirical {c}" for c in cols]
            + [f"Proposed {c}" for c in cols])


IDENTIFICATION_HEADER = [
    "Ind.", "Sess.", "training runs", "Corr.", "R2 (fit)", "MSE (fit, deg^2)",
    "R2 (held out)", "free-run RMSE (held out, deg)", "persistence RMSE (held out, deg)",
]


def identification_rows(sessions: Sequence[Summary]) -> list[list[str]]:
    """Table 4 plus free run: Corr., R^2 and MSE on the training data, then on held-out data.

    "Held out" is the session's two tuned runs, recorded after the model was trained.
    """
    rows = []
    for name, group in _by_subject(sessions):
        for s in group:
            ident = s["identification"]
            fit_, held = ident["fit"], ident["held_out"]
            rows.append([name, s["label"], str(len(ident["training_recordings"])),
                         fmt(ident["corr_pw_angle"], 4), fmt(fit_.get("one_step_r2")),
                         fmt(fit_.get("one_step_mse")), fmt(held.get("one_step_r2")),
                         fmt(held.get("free_run_rmse_deg"), 2),
                         fmt(held.get("persistence_rmse_deg"), 2)])
    return rows


GAINS_HEADER = ["Ind.", "Sess.", "rho_min (us)", "rho_max (us)", "upper bound (us)",
                "Sine (a1; a2; ks; beta)", "Step (a1; a2; ks; beta)", "Empirical"]


def gains_rows(sessions: Sequence[Summary]) -> list[list[str]]:
    """Table A.5 plus the session's PW band and empirical set."""
    rows = []
    for name, group in _by_subject(sessions):
        for s in group:
            rows.append([name, s["label"], f"{s['rho_min_us']:.0f}", f"{s['rho_max_us']:.0f}",
                         f"{s['pw_upper_us']:.0f}", fmt_gains(s["tuned_gains"]["sine"]),
                         fmt_gains(s["tuned_gains"]["step"]), fmt_gains(s["empirical_gains"])])
    return rows


COMPARISON_HEADER = [
    "Ind.", "Sess.", "free-run RMSE past data (deg)", "free-run RMSE current only (deg)",
    "sine RMSE past data (deg)", "sine RMSE current only (deg)",
    "step RMSE past data (deg)", "step RMSE current only (deg)",
]


def comparison_rows(sessions: Sequence[Summary]) -> list[list[str]]:
    """Past-data model vs a model of the session's identification run only (later sessions).

    Free-run RMSE on the session's real tuned runs; tracking RMSE of each model's tuned gains
    (the current-only gains run on an exact copy of the knee just before the real tuned run).
    """
    rows = []
    for name, group in _by_subject(sessions):
        for s in group:
            cur = s.get("current_only")
            if cur is None:
                continue
            row = [name, s["label"],
                   fmt(s["identification"]["held_out"].get("free_run_rmse_deg"), 2),
                   fmt(cur["held_out"].get("free_run_rmse_deg"), 2)]
            for ref in REFERENCES:
                row += [fmt(metric(s, ref, "tuned", "rmse_deg")),
                        fmt(cur["runs"].get(ref, {}).get("rmse_deg"))]
            rows.append(row)
    return rows


# --- headline --------------------------------------------------------------------------------

def headline(sessions: Sequence[Summary]) -> dict[str, dict[str, Any]]:
    """Per reference: mean RMSE over all runs of each gain set (non-NC), ratio and NC counts."""
    out: dict[str, dict[str, Any]] = {}
    for ref in REFERENCES:
        d: dict[str, Any] = {}
        for gain_set in ("empirical", "tuned"):
            vals = [metric(s, ref, gain_set, "rmse_deg") for s in sessions
                    if gain_set in s["runs"].get(ref, {})]
            ok = [float(v) for v in vals if v is not None]
            d[gain_set] = {"runs": len(vals), "nc": len(vals) - len(ok),
                           "mean_rmse_deg": float(np.mean(ok)) if ok else None,
                           "std_rmse_deg": float(np.std(ok)) if ok else None}
        emp, tun = d["empirical"]["mean_rmse_deg"], d["tuned"]["mean_rmse_deg"]
        d["ratio_tuned_to_empirical"] = tun / emp if emp and tun is not None else None
        cur = [s["current_only"]["runs"][ref]["rmse_deg"] for s in sessions
               if s.get("current_only") and ref in s["current_only"]["runs"]]
        past = [metric(s, ref, "tuned", "rmse_deg") for s in sessions if s.get("current_only")]
        d["later_sessions"] = {
            "runs": len(cur),
            "past_data_mean_rmse_deg": _mean(past), "current_only_mean_rmse_deg": _mean(cur),
            "past_data_nc": sum(v is None for v in past),
            "current_only_nc": sum(v is None for v in cur),
        }
        oracle = [s["plant_oracle"][ref]["rmse_deg"] for s in sessions
                  if s.get("plant_oracle") and ref in s["plant_oracle"]]
        if oracle:
            d["plant_oracle"] = {"runs": len(oracle), "nc": sum(v is None for v in oracle),
                                 "mean_rmse_deg": _mean(oracle)}
            paired = [metric(s, ref, "tuned", "rmse_deg") for s in sessions
                      if s.get("plant_oracle") and ref in s["plant_oracle"]]
            tun_o, ora = _mean(paired), _mean(oracle)
            d["ratio_tuned_to_oracle"] = tun_o / ora if tun_o is not None and ora else None
        d["prediction"] = _prediction(sessions, ref)
        d["by_session"] = _by_session(sessions, ref)
        _yardstick(d, sessions, ref)
        out[ref] = d
    return out


BASELINES = ("best_empirical_so_far", "incumbent", "population_set")
"""The yardstick's baselines (a), (b), (c): twins of the tuned run's plant state."""

HEADLINE_KEYS = (
    "first_session.ratio_tuned_to_empirical", "later_sessions.ratio_tuned_to_empirical",
    "paired.ratio", "paired.ci95", "ratio_tuned_to_ceiling",
    *(f"baselines.{b}.{k}" for b in BASELINES for k in ("ratio_tuned_to_baseline", "ci95")),
    "nc.tuned", "nc.empirical")
"""The keys of ``headline.<sine|step>`` every study fills (issue 25), dotted paths;
``ratio_tuned_to_ceiling`` is None without ``--oracle``, a ratio None without sessions of
its kind (e.g. no later session) and an interval None with fewer than two pairs."""


def headline_value(d: dict[str, Any], key: str) -> Any:
    """The value at a dotted path of :data:`HEADLINE_KEYS` in one reference's headline
    (KeyError if the path is missing)."""
    value: Any = d
    for part in key.split("."):
        value = value[part]
    return value


def _session_id(s: Summary) -> str:
    seed = s.get("individual_seed")
    return f"{s['subject']} {s['label']}" + (f" (individual {seed})" if seed is not None else "")


def _paired(rows: Sequence[tuple[Summary, float, float]]) -> dict[str, Any]:
    return paired_ratio([t for _s, t, _o in rows], [o for _s, _t, o in rows])


def _yardstick(d: dict[str, Any], sessions: Sequence[Summary], ref: str) -> None:
    """The paired headline of ``ref`` (issue 25) into ``d``: tuned vs the session's
    empirical set and vs the baselines, each on twins of the tuned run's plant state; the
    ceiling with ``--oracle``; NC runs counted with their whole-run RMSE and listed."""
    paired = [s for s in sessions if "tuned" in s["runs"].get(ref, {})
              and ref in (s.get("twins") or {})]

    def rows(other: str, group: Sequence[Summary], key: str = "rmse_reported_deg",
             ) -> list[tuple[Summary, float, float]]:
        return [(s, s["runs"][ref]["tuned"][key], s["twins"][ref][other][key]) for s in group
                if s["runs"][ref]["tuned"].get(key) is not None
                and s["twins"][ref][other].get(key) is not None]

    first = [s for s in paired if s["session"] == 1]
    later = [s for s in paired if s["session"] > 1]
    emp_rows = rows("empirical", paired)
    d["paired"] = {**_paired(emp_rows), "pairs": [
        {"session": _session_id(s), "tuned_rmse_deg": t, "empirical_rmse_deg": o,
         "ratio": t / o, "tuned_nc": s["runs"][ref]["tuned"]["nc"],
         "empirical_nc": s["twins"][ref]["empirical"]["nc"]} for s, t, o in emp_rows]}
    d["first_session"] = _group_ratio(rows("empirical", first))
    d["later_sessions"].update(_group_ratio(rows("empirical", later)))
    d["baselines"] = {}
    for name in BASELINES:
        b = _paired(rows(name, paired))
        d["baselines"][name] = {
            "ratio_tuned_to_baseline": b["ratio"], "ci95": b["ci95"], "n": b["n"],
            "first_session": _group_ratio(rows(name, first), "ratio_tuned_to_baseline"),
            "later_sessions": _group_ratio(rows(name, later), "ratio_tuned_to_baseline"),
            "nc": sum(bool(s["twins"][ref][name]["nc"]) for s in paired),
            "mean_rmse_deg": _mean(s["twins"][ref][name]["rmse_reported_deg"] for s in paired)}
    tuned_nc = [_session_id(s) for s in paired if s["runs"][ref]["tuned"]["nc"]]
    emp_nc = [_session_id(s) for s in paired if s["twins"][ref]["empirical"]["nc"]]
    real_emp_nc = [_session_id(s) for s in sessions
                   if s["runs"].get(ref, {}).get("empirical", {}).get("nc")]
    d["nc"] = {"tuned": len(tuned_nc), "empirical": len(emp_nc), "runs": len(paired),
               "tuned_sessions": tuned_nc, "empirical_sessions": emp_nc,
               "empirical_real_runs": len(real_emp_nc),
               "empirical_real_sessions": real_emp_nc,
               "rule": "an NC run counts with its RMSE over the whole run it made"}
    if ref == "step":
        settled = rows("empirical", paired, "rmse_after_5s_deg")
        d["after_5s"] = {**_paired(settled),
                         "tuned_mean_rmse_deg": _mean(t for _s, t, _o in settled),
                         "empirical_mean_rmse_deg": _mean(o for _s, _t, o in settled)}
        d["avstd_op"] = {name: _op(run for run in runs_)
                         for name, runs_ in (
                             ("tuned", [s["runs"][ref]["tuned"] for s in paired]),
                             ("empirical", [s["twins"][ref]["empirical"] for s in paired]))}
    ceiling = [s for s in paired if (s.get("ceiling") or {}).get(ref)]
    if ceiling:
        c_rows = [(s, s["runs"][ref]["tuned"]["rmse_reported_deg"],
                   s["ceiling"][ref]["rmse_deg"]) for s in ceiling]
        c = _paired(c_rows)
        d["ratio_tuned_to_ceiling"] = c["ratio"]
        sources: dict[str, int] = {}
        for s in ceiling:
            sources[s["ceiling"][ref]["source"]] = sources.get(s["ceiling"][ref]["source"],
                                                               0) + 1
        d["ceiling"] = {"ratio_tuned_to_ceiling": c["ratio"], "ci95": c["ci95"], "n": c["n"],
                        "first_session": _group_ratio(
                            [r for r in c_rows if r[0]["session"] == 1],
                            "ratio_tuned_to_ceiling"),
                        "mean_rmse_deg": _mean(o for _s, _t, o in c_rows),
                        "best_source_counts": sources,
                        "plant_runs_per_search": _mean(s["ceiling"][ref]["plant_runs"]
                                                       for s in ceiling),
                        "mean_search_s": _mean(s["ceiling"][ref]["elapsed_s"]
                                               for s in ceiling)}
    else:
        d["ratio_tuned_to_ceiling"] = None


def _group_ratio(rows: Sequence[tuple[Summary, float, float]],
                 key: str = "ratio_tuned_to_empirical") -> dict[str, Any]:
    p = _paired(rows)
    return {key: p["ratio"], "ci95": p["ci95"], "n": p["n"],
            "max_pair_ratio": max((t / o for _s, t, o in rows), default=None)}


def _op(runs: Iterable[Summary]) -> dict[str, Any]:
    ops = [r["avstd_op_deg"] for r in runs if r.get("avstd_op_deg") is not None]
    return {"runs": len(ops), "mean_op_deg": _mean(o[0] for o in ops),
            "mean_op_std_deg": _mean(o[1] for o in ops)}


def _by_session(sessions: Sequence[Summary], ref: str) -> list[dict[str, Any]]:
    """Per session number (1, 2, ...): runs, NC counts and mean RMSE of the tuned, empirical
    and (with ``--oracle``) plant-tuned gains: the learning curve over sessions."""
    rows = []
    for number in sorted({int(s["session"]) for s in sessions}):
        group = [s for s in sessions if s["session"] == number]
        row: dict[str, Any] = {"session": number}
        for gain_set in ("tuned", "empirical"):
            vals = [metric(s, ref, gain_set, "rmse_deg") for s in group
                    if gain_set in s["runs"].get(ref, {})]
            row[gain_set] = {"runs": len(vals), "nc": sum(v is None for v in vals),
                             "mean_rmse_deg": _mean(vals)}
        oracle = [s["plant_oracle"][ref]["rmse_deg"] for s in group
                  if s.get("plant_oracle") and ref in s["plant_oracle"]]
        if oracle:
            row["plant_oracle"] = {"runs": len(oracle), "nc": sum(v is None for v in oracle),
                                   "mean_rmse_deg": _mean(oracle)}
        rows.append(row)
    return rows


def _prediction(sessions: Sequence[Summary], ref: str) -> dict[str, Any]:
    """Closed-loop prediction quality of the tunings of ``ref``: the median Spearmans of the
    ranking checks (the tuner's cost, the model's RMSE), and the medians over the tuned runs
    of the model-vs-real errors."""
    checks = [s["ranking"][ref] for s in sessions if s.get("ranking") and ref in s["ranking"]]
    tuned = [s["runs"][ref]["tuned"] for s in sessions if "tuned" in s["runs"].get(ref, {})]

    def median(values: Iterable[float | None]) -> float | None:
        ok = [float(v) for v in values if v is not None]
        return float(np.median(ok)) if ok else None

    return {"tunings_checked": len(checks),
            "median_spearman": median(c["spearman"] for c in checks),
            "median_spearman_rmse": median(c.get("spearman_rmse") for c in checks),
            "median_sim_vs_real_rmse_deg": median(t.get("sim_vs_real_rmse_deg") for t in tuned),
            "median_abs_rmse_error_deg": median(t.get("abs_rmse_error_deg") for t in tuned)}


def _mean(values: Iterable[float | None]) -> float | None:
    ok = [float(v) for v in values if v is not None]
    return float(np.mean(ok)) if ok else None


def headline_rows(h: dict[str, dict[str, Any]]) -> list[list[str]]:
    """Rows of the headline table (one per reference)."""
    rows = []
    for ref, d in h.items():
        e, t = d["empirical"], d["tuned"]
        rows.append([ref, f"{fmt(e['mean_rmse_deg'], 2)} ({fmt(e['std_rmse_deg'], 2)})",
                     f"{fmt(t['mean_rmse_deg'], 2)} ({fmt(t['std_rmse_deg'], 2)})",
                     fmt(d["ratio_tuned_to_empirical"], 2), f"{e['nc']}/{e['runs']}",
                     f"{t['nc']}/{t['runs']}", fmt(d.get("ratio_tuned_to_oracle"), 2),
                     fmt(d["prediction"]["median_spearman"], 2),
                     fmt(d["prediction"].get("median_spearman_rmse"), 2),
                     fmt(d["prediction"]["median_sim_vs_real_rmse_deg"], 2)])
    return rows


HEADLINE_HEADER = ["reference", "empirical RMSE mean (std, deg)", "tuned RMSE mean (std, deg)",
                   "tuned / empirical", "empirical NC", "tuned NC", "tuned / plant-tuned",
                   "median ranking Spearman (tuner's cost)",
                   "median ranking Spearman (model's RMSE)", "median sim vs real (deg)"]


ORACLE_HEADER = ["Ind.", "Sess.", "sine empirical (deg)", "sine tuned on model (deg)",
                 "sine tuned on plant (deg)", "step empirical (deg)",
                 "step tuned on model (deg)", "step tuned on plant (deg)"]


def oracle_rows(sessions: Sequence[Summary]) -> list[list[str]]:
    """Diagnostic: RMSE of the empirical, model-tuned and plant-tuned (perfect model) gains."""
    rows = []
    for name, group in _by_subject(sessions):
        for s in group:
            oracle = s.get("plant_oracle")
            if not oracle:
                continue
            row = [name, s["label"]]
            for ref in REFERENCES:
                row += [fmt(metric(s, ref, "empirical", "rmse_deg")),
                        fmt(metric(s, ref, "tuned", "rmse_deg")),
                        fmt(oracle.get(ref, {}).get("rmse_deg"))]
            rows.append(row)
    return rows


BY_SESSION_HEADER = ["Sess.", "runs", "sine empirical (deg)", "sine tuned (deg)",
                     "sine plant-tuned (deg)", "step empirical (deg)", "step tuned (deg)",
                     "step plant-tuned (deg)"]


def by_session_rows(h: dict[str, dict[str, Any]]) -> list[list[str]]:
    """The learning curve: mean RMSE per session number and gain set (NC runs counted)."""
    rows = []
    for i, sine in enumerate(h["sine"]["by_session"]):
        step = h["step"]["by_session"][i]
        row = [str(sine["session"]), str(sine["tuned"]["runs"])]
        for d in (sine, step):
            row += [_fmt_nc(d["empirical"]), _fmt_nc(d["tuned"]),
                    _fmt_nc(d["plant_oracle"]) if "plant_oracle" in d else "-"]
        rows.append(row)
    return rows


def _fmt_nc(d: dict[str, Any]) -> str:
    text = fmt(d["mean_rmse_deg"], 2)
    return text + (f" ({d['nc']} NC)" if d["nc"] else "")


# --- the yardstick (issue 25) -------------------------------------------------------------

YARDSTICK_HEADER = [
    "reference", "pairs", "tuned / empirical (paired) [95 % CI]", "first session",
    "later sessions", "tuned / best empirical so far", "tuned / incumbent",
    "tuned / population set", "tuned / ceiling", "NC tuned", "NC empirical",
    "step after 5 s: tuned / empirical", "AvStd OP tuned; empirical (deg)"]


def _ratio_ci(ratio: float | None, ci: Sequence[float] | None) -> str:
    if ratio is None:
        return "-"
    return f"{ratio:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def yardstick_rows(h: dict[str, dict[str, Any]]) -> list[list[str]]:
    """The headline's paired ratios per reference (study.json's ``headline.<ref>`` keys)."""
    rows = []
    for ref, d in h.items():
        if "paired" not in d:
            continue
        b = d["baselines"]
        op = d.get("avstd_op")
        rows.append([
            ref, str(d["paired"]["n"]), _ratio_ci(d["paired"]["ratio"], d["paired"]["ci95"]),
            _ratio_ci(d["first_session"]["ratio_tuned_to_empirical"], d["first_session"]["ci95"]),
            _ratio_ci(d["later_sessions"]["ratio_tuned_to_empirical"],
                      d["later_sessions"]["ci95"]),
            *(_ratio_ci(b[n]["ratio_tuned_to_baseline"], b[n]["ci95"]) for n in BASELINES),
            _ratio_ci(d.get("ratio_tuned_to_ceiling"), (d.get("ceiling") or {}).get("ci95")),
            f"{d['nc']['tuned']}/{d['nc']['runs']}", f"{d['nc']['empirical']}/{d['nc']['runs']}",
            _ratio_ci(d["after_5s"]["ratio"], d["after_5s"]["ci95"]) if "after_5s" in d else "-",
            (f"{fmt(op['tuned']['mean_op_deg'], 1)} ({fmt(op['tuned']['mean_op_std_deg'], 2)}); "
             f"{fmt(op['empirical']['mean_op_deg'], 1)} "
             f"({fmt(op['empirical']['mean_op_std_deg'], 2)})") if op else "-"])
    return rows


PAIRS_HEADER = ["reference", "session", "tuned RMSE (deg)", "empirical RMSE on the twin (deg)",
                "ratio", "NC"]


def pairs_rows(h: dict[str, dict[str, Any]]) -> list[list[str]]:
    """Every pair of the paired comparison, NC runs marked (never dropped)."""
    rows = []
    for ref, d in h.items():
        for p in (d.get("paired") or {}).get("pairs", []):
            nc = ", ".join(n for n, flag in (("tuned", p["tuned_nc"]),
                                             ("empirical", p["empirical_nc"])) if flag)
            rows.append([ref, p["session"], fmt(p["tuned_rmse_deg"], 2),
                         fmt(p["empirical_rmse_deg"], 2), fmt(p["ratio"], 2), nc or "-"])
    return rows
