"""The per-patient history page's read model: the patient's progress across sessions (the
page opens at it), the paper's tables, bar plots, every run.

Only complete runs (``Run.complete``: reached their planned duration, see docs/ui.md) count in
the tables and the means; the incomplete ones are listed apart with their stop cause in words.

:func:`learning_view` is what the Bayesian optimiser learns from (docs/bayes.md): every
controlled run's gains and outcome over the sessions (the proposal's runs marked), and the
learning curve per reference: per session the RMSE of the tuned and the empirical run, the
best so far, and what the optimiser expected of the gains it proposed for that session.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.models import Clinic, Patient, Run, TherapySession, TuningRecord
from backend.services import modeling, sessions
from backend.services.modeling import PROPOSAL_SOURCE
from backend.services.pages import run_view
from backend.states import RUN_FINISHED

REFERENCES = ("sine", "step")
SOURCES = ("empirical", "tuned")


def _mean_std(values: Sequence[float | None]) -> tuple[float | None, float | None, int]:
    xs = [float(v) for v in values if v is not None]
    if not xs:
        return None, None, 0
    m = sum(xs) / len(xs)
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / len(xs)), len(xs)


def counted_run(run_list: Sequence[Run], reference: str, source: str) -> Run | None:
    """The run of a session that stands for (reference, gains source): its last complete one
    (a voided run never does)."""
    hits = [r for r in run_list if r.kind in ("controlled", "imported") and r.complete
            and r.reference == reference and r.role == source and r.metrics
            and r.voided_at is None]
    return hits[-1] if hits else None


def _cell(run: Run | None) -> dict[str, Any]:
    m = (run.metrics or {}) if run else {}
    avstd = m.get("avstd_op_deg") or [None, None]
    return {"run_id": run.id if run else None, "rmse": m.get("rmse_deg"),
            "tec": m.get("tec_s"), "avg": avstd[0], "std": avstd[1],
            "gains": run_view(run)["gains"] if run else None}


def history_tables(session_list: Sequence[TherapySession], run_list: Sequence[Run],
                   tunings: Sequence[TuningRecord]) -> dict[str, Any]:
    """The paper's per-patient tables: metrics per session (empirical vs tuned), gains."""
    by_session: dict[int | None, list[Run]] = {}
    for r in run_list:
        by_session.setdefault(r.session_id, []).append(r)
    rows, gains_rows = [], []
    cols: dict[str, list[float | None]] = {}
    for s in session_list:
        row: dict[str, Any] = {"session": s, "cells": {}}
        for ref in REFERENCES:
            for src in SOURCES:
                run = counted_run(by_session.get(s.id, []), ref, src)
                cell = _cell(run)
                row["cells"][f"{ref}_{src}"] = cell
                for key in ("rmse", "tec", "avg"):
                    cols.setdefault(f"{ref}_{src}_{key}", []).append(cell[key] if run else None)
        rows.append(row)
        chosen = {t.reference: t.chosen_gains for t in tunings
                  if t.session_id == s.id and t.chosen_gains}
        gains_rows.append({"session": s, "tuned": chosen,
                           "empirical": {ref: row["cells"][f"{ref}_empirical"]["gains"]
                                         for ref in REFERENCES}})
    summary = {k: _mean_std(v) for k, v in cols.items()}
    return {"rows": rows, "summary": summary, "gains_rows": gains_rows}


def candidate_trace(candidate: dict[str, Any], settings: dict[str, Any]) -> dict[str, Any] | None:
    """The simulated response of a candidate, whichever way the tuner stored it."""
    resp = candidate.get("response") or candidate
    angle = resp.get("angle_deg")
    t = resp.get("t_s") or settings.get("t_s")
    if not angle or not t:
        return None
    return {"t_s": t, "angle_deg": angle, "pw_us": resp.get("pw_us"),
            "ref_deg": resp.get("ref_deg") or settings.get("ref_deg")}


def simulated_traces(run_list: Sequence[Run],
                     tunings: Sequence[TuningRecord]) -> dict[int, dict[str, Any]]:
    """Per tuned run, the model's simulated response of its gains (the chosen candidate)."""
    by_id = {t.id: t for t in tunings}
    out: dict[int, dict[str, Any]] = {}
    for r in run_list:
        tr = by_id.get(r.tuning_result_id or 0)
        if tr is None or tr.chosen_index is None or tr.chosen_index >= len(tr.candidates):
            continue
        trace = candidate_trace(tr.candidates[tr.chosen_index], tr.settings)
        if trace:
            out[r.id] = {**trace, "model_version_id": tr.model_version_id}
    return out


GAIN_KEYS = ("alpha1", "alpha2", "ks", "beta")


def _gain_origin(run: Run, by_id: dict[int, TuningRecord]) -> str:
    """"empirical", "proposal" (the optimiser's gains were chosen) or "tuned" (the IGA's)."""
    if run.role != "tuned":
        return str(run.role)
    tr = by_id.get(run.tuning_result_id or 0)
    if tr is not None and tr.chosen_index is not None and tr.chosen_index < len(tr.candidates) \
            and tr.candidates[tr.chosen_index].get("source") == PROPOSAL_SOURCE:
        return "proposal"
    return "tuned"


def learning_view(session_list: Sequence[TherapySession], run_list: Sequence[Run],
                  tunings: Sequence[TuningRecord]) -> dict[str, Any]:
    """Per reference: ``tried`` (every finished controlled run with its gains: session,
    gains, RMSE (None = NC), origin, complete, stop cause) and ``curve`` (per session: the
    counted tuned and empirical RMSE, the best RMSE so far, and the expected RMSE with its 90 %
    interval of the proposal prepared for that session, if any)."""
    numbers = {s.id: s.number for s in session_list}
    by_id = {t.id: t for t in tunings}
    out: dict[str, Any] = {}
    for ref in REFERENCES:
        tried: list[dict[str, Any]] = []
        for r in run_list:
            if r.kind not in ("controlled", "imported") or r.reference != ref \
                    or r.role not in SOURCES or r.voided_at is not None \
                    or r.status not in RUN_FINISHED or r.alpha1 is None:
                continue
            tried.append({"run_id": r.id, "session": numbers.get(r.session_id or 0),
                          "gains": dict(zip(GAIN_KEYS, (r.alpha1, r.alpha2, r.ks, r.beta),
                                            strict=True)),
                          "rmse_deg": (r.metrics or {}).get("rmse_deg"),
                          "origin": _gain_origin(r, by_id), "complete": r.complete,
                          "stop_cause": r.stop_cause})
        curve: dict[str, list[Any]] = {"sessions": [], "tuned": [], "empirical": [],
                                       "best_so_far": [], "expected": [], "expected_lo": [],
                                       "expected_hi": []}
        best: float | None = None
        for s in session_list:
            mine = [r for r in run_list if r.session_id == s.id]
            cells = {src: _cell(counted_run(mine, ref, src))["rmse"] for src in SOURCES}
            done: list[float] = [float(t["rmse_deg"]) for t in tried
                                 if t["session"] == s.number and t["complete"]
                                 and t["rmse_deg"] is not None]
            if done:
                best = min([*done, *([best] if best is not None else [])])
            prop = next(((t.settings.get("bayes") or {}).get("proposal")
                         for t in reversed(tunings) if t.session_id == s.id
                         and t.reference == ref and (t.settings.get("bayes") or {}).get(
                             "proposal")), None)
            interval = (prop or {}).get("rmse_interval_deg") or [None, None]
            curve["sessions"].append(f"S{s.number}")
            curve["tuned"].append(cells["tuned"])
            curve["empirical"].append(cells["empirical"])
            curve["best_so_far"].append(best)
            curve["expected"].append((prop or {}).get("expected_rmse_deg"))
            curve["expected_lo"].append(interval[0])
            curve["expected_hi"].append(interval[1])
        out[ref] = {"tried": tried, "curve": curve}
    return out


def progress_view(session_list: Sequence[TherapySession],
                  run_list: Sequence[Run]) -> dict[str, list[Any]]:
    """The patient's progress across sessions, one list per series (index = session, oldest
    first), for the chart at the top of the history page.

    ``sessions`` ("S1", ...), ``dates`` (ISO), ``rho_min_us``, ``rho_max_us``,
    ``pw_upper_us`` (the session's PW bound), ``current_ma``, ``comfort_0_10`` (the
    session's rating) and per reference ``rmse_<ref>_deg``: the best tracking RMSE of the
    session's counted runs of that reference (tuned or empirical gains; None when neither
    counted, or both were NC). None wherever a session has no value.
    """
    by_session: dict[int | None, list[Run]] = {}
    for r in run_list:
        by_session.setdefault(r.session_id, []).append(r)
    out: dict[str, list[Any]] = {k: [] for k in (
        "sessions", "dates", "rho_min_us", "rho_max_us", "pw_upper_us", "current_ma",
        "comfort_0_10", *(f"rmse_{ref}_deg" for ref in REFERENCES))}
    for s in session_list:
        out["sessions"].append(f"S{s.number}")
        out["dates"].append(s.session_date.isoformat())
        for key in ("rho_min_us", "rho_max_us", "pw_upper_us", "current_ma", "comfort_0_10"):
            out[key].append(getattr(s, key))
        mine = by_session.get(s.id, [])
        for ref in REFERENCES:
            rmses = [_cell(counted_run(mine, ref, src))["rmse"] for src in SOURCES]
            finite = [float(v) for v in rmses if v is not None]
            out[f"rmse_{ref}_deg"].append(min(finite) if finite else None)
    return out


def history_page(db: Session, *, patient: Patient) -> dict[str, Any]:
    """Per-patient history: the paper's tables, RMSE bar plots and every run's plot."""
    session_list = sessions.list_sessions(db, patient_id=patient.id)
    run_list = list(db.scalars(select(Run).where(Run.patient_id == patient.id)
                               .order_by(Run.id)))
    tunings = list(db.scalars(select(TuningRecord).where(TuningRecord.patient_id == patient.id)
                              .order_by(TuningRecord.id)))
    models = modeling.list_model_versions(db, patient_id=patient.id)
    tables = history_tables(session_list, run_list, tunings)
    bars = {ref: {"sessions": [f"S{row['session'].number}" for row in tables["rows"]],
                  **{src: [row["cells"][f"{ref}_{src}"]["rmse"] for row in tables["rows"]]
                     for src in SOURCES}}
            for ref in REFERENCES}
    numbers = {s.id: s.number for s in session_list}
    shown = [run_view(r) | {"session_number": numbers.get(r.session_id or 0)}
             for r in run_list if r.status in RUN_FINISHED and r.n_samples]
    return {"patient": patient, "sessions": session_list, "tables": tables, "models": models,
            "lineage": {mv.id: modeling.model_lineage(db, model_id=mv.id) for mv in models},
            "bars": bars, "runs": shown,
            "learning": learning_view(session_list, run_list, tunings),
            "progress": progress_view(session_list, run_list),
            "incomplete": [r for r in shown if r["kind"] in ("controlled", "imported")
                           and not r["complete"]],
            "simulated": simulated_traces(run_list, tunings),
            "clinic": db.get(Clinic, patient.clinic_id)}
