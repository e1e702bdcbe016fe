"""Read models of the clinician UI's pages: one function per page, plain data for the templates.

The router (``backend/routers/ui.py``) only authorizes, audits and renders; what a page shows
is computed here from the domain services. Runs are shown as the API's ``RunOut`` (one shape
for the JSON API, the page data and the templates) plus their stop cause in words.
"""

from __future__ import annotations

import datetime as dt
import itertools
from collections.abc import Sequence
from typing import Any
from urllib.parse import urlencode
from zoneinfo import available_timezones

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.models import (
    COMPLETE_FRACTION,
    Clinic,
    Device,
    Job,
    Patient,
    Run,
    TherapySession,
    TuningRecord,
)
from backend.schemas import RunOut
from backend.services import accounts, audit_log, modeling, patients, sessions
from backend.services import recording_store as store
from backend.services import runs as runs_service
from backend.services.run_text import stop_causes_json, stop_text
from backend.services.tuning_view import (
    IN_BAND_FRACTION,
    candidate_views,
    incumbent_view,
    model_warnings,
    proposal_view,
    recommendation,
)
from backend.states import JOB_PENDING, RUN_ACTIVE, RUN_FINISHED, page_vocabulary
from nmes import paper
from nmes.control import STIMULATOR_PW_LIMIT_US
from nmes.paper import IDENTIFICATION_RUN_S, THETA_MIN_DEG
from nmes.protocols import (
    DEFAULT_REST_S,
    PW_UPPER_HEADROOM_FRACTION,
    PW_UPPER_HEADROOM_US,
    RHO_SEARCH_MAX_STEPS,
    session_pw_upper_us,
)
from nmes.references import RUN_DURATION_S, STEP_DEG, TRANSIENT_S

STEP_PAGES = {  # session state -> the slug of its wizard page
    "setup": "setup", "motor_point": "motor-point", "rho_tests": "rho",
    "identification": "identification", "tuning": "tuning", "controlled": "controlled",
    "closed": "summary",
}
STEP_TITLES = {"setup": "Setup", "motor_point": "Motor point", "rho_tests": "rho tests",
               "identification": "Identification run", "tuning": "Tuning",
               "controlled": "Controlled runs", "closed": "Closed"}
RHO_REST_S = DEFAULT_REST_S
"""The bridge's rest between two steps of the automatic rho search (docs/bridge.md); the page
counts it down from the bridge's own ``rest_left_s`` column."""
JOB_LABELS = {
    ("train_model", None): "Training the patient's model",
    ("tune_gains", None): "Tuning the gains",
    ("prepare_next_session", "current"): "Training the model and tuning the gains for this session",
    ("prepare_next_session", "next"):
        "Preparing the next session (model retrained on all past data, gains tuned)",
}
"""What a job does, in the clinician's words, by (kind, target)."""
PW_UPPER_RULE = {"headroom_fraction": PW_UPPER_HEADROOM_FRACTION,
                 "headroom_us": PW_UPPER_HEADROOM_US, "limit_us": STIMULATOR_PW_LIMIT_US}
"""The parameters of :func:`nmes.protocols.session_pw_upper_us`, for the rho page's script
(which fills the bound in again when the clinician edits rho_max)."""
CONTROLLED_PLAN = (("sine", "tuned"), ("sine", "empirical"), ("step", "tuned"),
                   ("step", "empirical"))
"""The controlled runs planned in a session (SPEC section 2), in the order the page offers
them: per reference the tuned gains, then the empirical gains of the paper."""
NEAR_BOUND_FRACTION = 0.95
"""The live run warns of fatigue when the delivered PW stays at or above this fraction of the
run's PW bound ..."""
NEAR_BOUND_HOLD_S = 3.0
"""... for this long (s): the controller has no room left to extend the knee further."""
DEFAULT_STEP_PW_US = 150
"""The rho page's first step PW (µs) when neither this nor a past session gives one."""


def run_view(run: Run) -> dict[str, Any]:
    """A run for the pages (JSON-ready): the API's RunOut, its gains and its end in words."""
    out = RunOut.model_validate(run).model_dump(mode="json")
    out["gains"] = ({k: out[k] for k in ("alpha1", "alpha2", "ks", "beta")}
                    if run.alpha1 is not None else None)
    out["ended_at"] = out["finished_at"]
    out["stop"] = stop_text(run.stop_cause, run.timing)
    return out


# --- patients --------------------------------------------------------------------------------

def patient_list_page(db: Session, *, clinic_id: int | None, query: str,
                      condition: str) -> dict[str, Any]:
    """The patient list: search results (one clinic, or all for ``clinic_id`` None)."""
    items, total = patients.search_patients(db, clinic_id=clinic_id, query=query or None,
                                            condition=condition or None, limit=200)
    clinics = {c.id: c.name for c in db.scalars(select(Clinic))}
    return {"items": items, "total": total, "q": query, "condition": condition,
            "clinics": clinics}


def new_patient_page(db: Session, *, is_admin: bool) -> dict[str, Any]:
    """The form that creates a patient (admins choose the clinic)."""
    return {"clinics": list(db.scalars(select(Clinic).order_by(Clinic.name))) if is_admin
            else []}


def next_session_status(db: Session, patient: Patient,
                        session_list: Sequence[TherapySession]) -> dict[str, Any]:
    """What is ready for the patient's next session: model, tuned gains, preparation job."""
    job = db.scalar(select(Job).where(Job.patient_id == patient.id,
                                      Job.kind == "prepare_next_session")
                    .order_by(Job.id.desc()).limit(1))
    since = max((s.closed_at for s in session_list if s.closed_at), default=None)
    stmt = select(TuningRecord.reference).where(TuningRecord.patient_id == patient.id)
    if since is not None:
        stmt = stmt.where(TuningRecord.created_at >= since)
    open_ids = [s.id for s in session_list if s.state != "closed"]
    stmt = stmt.where((TuningRecord.session_id.is_(None)) | (TuningRecord.session_id.in_(open_ids)))
    return {**model_state(db, patient.id), "job": job,
            "gains_ready": sorted(set(db.scalars(stmt)))}


def model_state(db: Session, patient_id: int) -> dict[str, Any]:
    """The newest model and whether it is fresh: trained after the newest training recording."""
    models = modeling.list_model_versions(db, patient_id=patient_id)  # newest first
    model = models[0] if models else None
    newest = max((r.finished_at for r in runs_service.training_runs(db, patient_id=patient_id)
                  if r.finished_at), default=None)
    fresh = model is not None and (newest is None or model.created_at >= newest)
    return {"model": model, "model_fresh": fresh, "model_warnings": model_warnings(models[::-1])}


def patient_page(db: Session, *, patient: Patient) -> dict[str, Any]:
    """Profile, sessions and the next session's status."""
    session_list = sessions.list_sessions(db, patient_id=patient.id)
    return {"patient": patient, "sessions": session_list,
            "open_session": next((s for s in session_list if s.state != "closed"), None),
            "step_pages": STEP_PAGES, "step_titles": STEP_TITLES,
            "status": next_session_status(db, patient, session_list),
            "clinic": db.get(Clinic, patient.clinic_id)}


# --- the session wizard ----------------------------------------------------------------------

def rho_points(db: Session, run_list: Sequence[Run]) -> list[dict[str, Any]]:
    """(PW, angle reached) of every finished rho step of a session.

    Steps reported by the bridge are used as they are; a single step without a report gives
    the median angle of its last second. A step that ended early is marked ``complete``
    False: it is shown, never used for the suggestion (its angle may not have settled).
    """
    points: list[dict[str, Any]] = []
    for run in run_list:
        if run.kind != "rho_test" or run.status not in RUN_FINISHED:
            continue
        steps = (run.rho_result or {}).get("steps") or []
        about = {"run_id": run.id, "id": run.id, "mode": run.mode or "", "status": run.status,
                 "complete": run.complete, "stop": stop_text(run.stop_cause, run.timing),
                 "stop_t_s": run.stop_t_s, "duration_s": run.duration_s}
        if steps:
            points += [{"pw_us": float(s["pw_us"]), "angle_deg": float(s["angle_deg"]), **about}
                       for s in steps]
        elif run.mode == "single" and run.pw_us is not None and run.n_samples:
            cols = store.load_columns(db, run_id=run.id, columns=["t_s", "angle_deg"])
            t, angle = cols["t_s"], cols["angle_deg"]
            tail = sorted(angle[t >= t[-1] - 1.0])
            points.append({"pw_us": float(run.pw_us), **about,
                           "angle_deg": float(tail[len(tail) // 2])})
        else:  # ended before it recorded a step: listed with its cause, no point
            points.append({"pw_us": run.pw_us, "angle_deg": None, **about})
    return points


def suggest_rho(points: Sequence[dict[str, Any]], run_list: Sequence[Run],
                theta_min_deg: float, theta_max_deg: float) -> dict[str, float | None]:
    """rho_min / rho_max: the automatic search's result, else interpolated from the points
    of complete steps; with the session's default PW bound for that rho_max
    (:func:`nmes.protocols.session_pw_upper_us`, None without rho_max)."""
    found: dict[str, float | None] = {}
    for run in reversed(run_list):
        res = run.rho_result or {}
        if run.mode == "auto" and run.status in RUN_FINISHED and res.get("rho_min_us"):
            found = {"rho_min_us": res.get("rho_min_us"), "rho_max_us": res.get("rho_max_us")}
            break
    if not found:
        ordered = sorted((p["pw_us"], p["angle_deg"]) for p in points
                         if p["complete"] and p["angle_deg"] is not None)
        found = {"rho_min_us": _crossing(ordered, theta_min_deg),
                 "rho_max_us": _crossing(ordered, theta_max_deg)}
    rho_max = found["rho_max_us"]
    return {**found, "pw_upper_us": session_pw_upper_us(rho_max) if rho_max else None}


def rho_hints(points: Sequence[dict[str, Any]], suggestion: dict[str, float | None],
              theta_min_deg: float, theta_max_deg: float) -> list[str]:
    """What to run next when the complete steps do not bracket an angle yet: one sentence per
    missing suggestion (rho_min, rho_max), naming the step that shows why."""
    done = sorted((p["pw_us"], p["angle_deg"]) for p in points
                  if p["complete"] and p["angle_deg"] is not None)
    if not done:
        return []
    (pw_lo, a_lo), (pw_hi, a_hi) = done[0], done[-1]
    hints = []
    for key, name, theta in (("rho_min_us", "rho_min", theta_min_deg),
                             ("rho_max_us", "rho_max", theta_max_deg)):
        if suggestion.get(key) is not None:
            continue
        if a_lo >= theta:
            hints.append(f"Every complete step already reached {theta:.0f} deg (the lowest, "
                         f"{pw_lo:.0f} µs, gave {a_lo:.1f} deg): run a step at a lower PW to "
                         f"find {name}.")
        elif a_hi < theta:
            hints.append(f"No complete step reached {theta:.0f} deg yet (the highest, "
                         f"{pw_hi:.0f} µs, gave {a_hi:.1f} deg): run a step at a higher PW to "
                         f"find {name}.")
        else:
            hints.append(f"The angles do not rise steadily with the PW around {theta:.0f} deg: "
                         f"repeat a step there to find {name}.")
    return hints


def _crossing(ordered: Sequence[tuple[float, float]], theta_deg: float) -> float | None:
    for (p0, a0), (p1, a1) in itertools.pairwise(ordered):
        if a0 < theta_deg <= a1 and a1 > a0:
            return round(p0 + (theta_deg - a0) * (p1 - p0) / (a1 - a0))
    return None


def ran_s(run: Run) -> float:
    """How long a finished run ran (s): its planned duration when it completed, else the time
    it stopped at (0 for a run that is not finished or stopped before it started)."""
    if run.status == "completed":
        return float(run.duration_s)
    return float(run.stop_t_s or 0.0) if run.status in RUN_FINISHED else 0.0


def controlled_plan(run_list: Sequence[Run], tuned_refs: set[str]) -> dict[str, Any]:
    """The controlled runs of the session against the plan (:data:`CONTROLLED_PLAN`).

    Parameters
    ----------
    run_list : the session's runs.
    tuned_refs : the references with chosen tuned gains (a tuned run of another reference
        cannot be planned).

    Returns
    -------
    ``items`` (per planned run: reference, gains source, label, ``done`` = a complete run of
    it exists, ``available``), ``next`` (the first available run not done, or None),
    ``n_done`` / ``n_planned`` (over the available runs) and ``missing`` (labels of the
    available runs not done: what closing now gives up).
    """
    items = []
    for ref, src in CONTROLLED_PLAN:
        done = any(r.kind == "controlled" and r.reference == ref and r.gains_source == src
                   and r.complete for r in run_list)
        items.append({"reference": ref, "source": src, "label": f"{ref} reference, {src} gains",
                      "done": done, "available": src != "tuned" or ref in tuned_refs})
    planned = [i for i in items if i["available"]]
    todo = [i for i in planned if not i["done"]]
    return {"items": items, "next": todo[0] if todo else None,
            "n_done": len(planned) - len(todo), "n_planned": len(planned),
            "missing": [i["label"] for i in todo]}


def previous_rho(db: Session, session: TherapySession) -> dict[str, Any] | None:
    """rho_min / rho_max of the patient's last session that saved them (the rho page's
    starting point), or None."""
    last = db.scalar(select(TherapySession).where(
        TherapySession.patient_id == session.patient_id,
        TherapySession.number < session.number, TherapySession.rho_min_us.is_not(None))
        .order_by(TherapySession.number.desc()).limit(1))
    if last is None:
        return None
    return {"number": last.number, "rho_min_us": last.rho_min_us,
            "rho_max_us": last.rho_max_us}


def rho_step_pw_us(points: Sequence[dict[str, Any]], previous: dict[str, Any] | None) -> int:
    """The PW the rho page offers for the next step (µs): that of this session's last single
    step (the clinician goes on from there), else last session's rho_min, else
    :data:`DEFAULT_STEP_PW_US`."""
    singles = [p for p in points if p["mode"] == "single" and p["pw_us"] is not None]
    if singles:
        return round(max(singles, key=lambda p: p["run_id"])["pw_us"])
    if previous and previous.get("rho_min_us"):
        return round(previous["rho_min_us"])
    return DEFAULT_STEP_PW_US


def job_label(kind: str, params: dict[str, Any] | None) -> str:
    """The label of a job of ``kind`` (its ``target`` parameter decides for preparations)."""
    target = (params or {}).get("target") if kind == "prepare_next_session" else None
    return JOB_LABELS.get((kind, target), kind.replace("_", " "))


def _session_jobs(db: Session, session: TherapySession) -> list[dict[str, Any]]:
    jobs = db.scalars(select(Job).where(Job.session_id == session.id).order_by(Job.id))
    return [{"id": j.id, "kind": j.kind, "label": job_label(j.kind, j.params), "state": j.state,
             "progress": j.progress, "error": j.error} for j in jobs]


def session_today(session: TherapySession) -> tuple[float, float] | None:
    """The session's (PW0 = rho_min, PW upper bound) in us, once the rho tests set them."""
    if session.rho_min_us is None or session.pw_upper_us is None:
        return None
    return float(session.rho_min_us), float(session.pw_upper_us)


def tuning_recommendation(db: Session, tr: TuningRecord) -> dict[str, Any] | None:
    """:func:`~backend.services.tuning_view.recommendation` of a stored tuning result for its
    session (None for gains prepared for a session not opened yet)."""
    session = db.get(TherapySession, tr.session_id) if tr.session_id is not None else None
    if session is None:
        return None
    return recommendation(tr, session_number=session.number, today=session_today(session))


def _tuning_view(db: Session, session: TherapySession) -> list[dict[str, Any]]:
    latest: dict[str, TuningRecord] = {}  # one per reference: the newest tuning
    for tr in modeling.list_tuning_results(db, session_id=session.id):
        latest[tr.reference] = tr
    out = []
    for _, tr in sorted(latest.items()):
        rec = recommendation(tr, session_number=session.number, today=session_today(session))
        out.append({"id": tr.id, "reference": tr.reference, "candidates": tr.candidates,
                    "shown": candidate_views(tr, rec["index"]),
                    "proposal": proposal_view(tr, rec["index"]),
                    "incumbent": incumbent_view(tr), "recommendation": rec,
                    "preselected": rec["index"], "chosen_index": tr.chosen_index,
                    "settings": tr.settings,
                    "model_version_id": tr.model_version_id, "created_at": tr.created_at})
    return out


def empirical_set(session: TherapySession) -> dict[str, Any]:
    """The session's empirical gain set (:func:`nmes.paper.empirical_gains`): number, gains."""
    number = (session.number - 1) % len(paper.EMPIRICAL_GAINS) + 1
    return {"number": number, "gains": paper.gains_dict(paper.empirical_gains(session.number))}


def rest_view(db: Session, *, session: TherapySession) -> dict[str, Any]:
    """The clinic's rest between runs and what is left of it (:func:`runs.rest_left_s`)."""
    left_s, last = runs_service.rest_left_s(db, session=session)
    return {"rest_s": runs_service.clinic_rest_s(db, session), "rest_left_s": round(left_s, 1),
            "last_run_id": last.id if last is not None else None}


def session_guide(db: Session, *, session: TherapySession) -> dict[str, Any]:
    """What the wizard shows beside the session (the API's ``SessionDetail.guide``)."""
    run_list = runs_service.list_runs(db, session_id=session.id)
    suggestion = suggest_rho(rho_points(db, run_list), run_list, THETA_MIN_DEG,
                             STEP_DEG[session.patient.condition])
    return {"empirical_set": empirical_set(session), "rho_suggestion": suggestion,
            "rest": rest_view(db, session=session)}


def wizard_page(db: Session, *, session: TherapySession) -> dict[str, Any]:
    """Everything a wizard page shows, whatever its step."""
    patient = session.patient
    run_list = runs_service.list_runs(db, session_id=session.id)
    defaults = sessions.setup_defaults(db, session=session)
    active = next((r for r in run_list if r.status in RUN_ACTIVE), None)
    theta_max = STEP_DEG[patient.condition]
    points = rho_points(db, run_list)
    suggestion = suggest_rho(points, run_list, THETA_MIN_DEG, theta_max)
    has_identification = any(r.kind == "identification" for r in run_list)
    steps = [s for s in sessions.STATES if s != "identification"
             or defaults["needs_identification"] or has_identification]
    advice = sessions.RHO_ADVICE_FRACTION
    views = [run_view(r) for r in run_list]
    ended = [v for v in views if v["status"] in RUN_FINISHED]
    tuning, jobs = _tuning_view(db, session), _session_jobs(db, session)
    previous = previous_rho(db, session)
    return {
        "session": session, "patient": patient, "runs": views,
        "last_run": ended[-1] if ended else None,
        "active_run": run_view(active) if active else None, "defaults": defaults,
        "devices": list(db.scalars(select(Device).where(
            Device.clinic_id == patient.clinic_id, Device.revoked_at.is_(None))
            .order_by(Device.name))),
        "steps": steps, "step_pages": STEP_PAGES, "step_titles": STEP_TITLES,
        "theta_min_deg": THETA_MIN_DEG, "theta_max_deg": theta_max,
        "rho_points": points,
        "rho_suggestion": suggestion,
        "pw_upper_rule": PW_UPPER_RULE,
        "rho_hints": rho_hints(points, suggestion, THETA_MIN_DEG, theta_max),
        "pw_limit_us": STIMULATOR_PW_LIMIT_US, "advice_fraction": advice,
        "rho_advice": bool(session.rho_max_us
                           and session.rho_max_us >= advice * STIMULATOR_PW_LIMIT_US),
        "identification_s": IDENTIFICATION_RUN_S[patient.condition],
        "controlled_s": RUN_DURATION_S[patient.condition],
        "empirical_gains": paper.gains_dict(paper.empirical_gains(session.number)),
        "empirical_set": empirical_set(session), "rest": rest_view(db, session=session),
        "tuning": tuning, "jobs": jobs,
        # gains tuned for other rho values while their re-tune for today runs: wait for it
        "retuning": any(t["recommendation"]["stale"] for t in tuning)
        and any(j["kind"] == "tune_gains" and j["state"] in JOB_PENDING for j in jobs),
        "rho_rest_s": RHO_REST_S, "rho_search_steps": RHO_SEARCH_MAX_STEPS,
        "rho_search_s": runs_service.RHO_AUTO_MAX_S, "transient_s": TRANSIENT_S,
        "in_band_fraction": IN_BAND_FRACTION,
        "rest_s": paper.REST_BETWEEN_RUNS_S, "states": page_vocabulary(),
        "complete_fraction": COMPLETE_FRACTION,
        "stop_causes": stop_causes_json(), **model_state(db, patient.id),
        "previous_rho": previous, "rho_step_pw_us": rho_step_pw_us(points, previous),
        "controlled_plan": controlled_plan(run_list, {t["reference"] for t in tuning
                                                      if t["chosen_index"] is not None}),
        "clock": {"session_started_at": session.created_at,
                  "stimulation_s": sum(ran_s(r) for r in run_list)},
        "near_bound_fraction": NEAR_BOUND_FRACTION, "near_bound_hold_s": NEAR_BOUND_HOLD_S,
    }


# --- admin -----------------------------------------------------------------------------------

def _clinics(db: Session, clinic_id: int | None) -> list[Clinic]:
    stmt = select(Clinic).order_by(Clinic.name)
    return list(db.scalars(stmt if clinic_id is None else stmt.where(Clinic.id == clinic_id)))


def admin_users_page(db: Session, *, clinic_id: int | None = None) -> dict[str, Any]:
    """Users: list, create, (de)activate (of ``clinic_id`` only, for a clinic admin)."""
    clinics = _clinics(db, clinic_id)
    users = sorted(accounts.list_users(db, clinic_id=clinic_id), key=lambda u: u.username)
    return {"users": users, "clinics": clinics, "clinic_names": {c.id: c.name for c in clinics},
            "tab": "users"}


def admin_clinics_page(db: Session, *, clinic_id: int | None = None) -> dict[str, Any]:
    """Clinics: list, create, set their time zone (offered from the IANA names)."""
    return {"clinics": _clinics(db, clinic_id), "tab": "clinics",
            "timezones": sorted(available_timezones())}


def admin_devices_page(db: Session, *, clinic_id: int | None = None) -> dict[str, Any]:
    """Devices: register (token shown once), new token, revoke."""
    clinics = _clinics(db, clinic_id)
    return {"devices": accounts.list_devices(db, clinic_id=clinic_id), "clinics": clinics,
            "clinic_names": {c.id: c.name for c in clinics}, "tab": "devices"}


def admin_audit_page(db: Session, query: audit_log.AuditFilter, *, limit: int,
                     before_id: int | None = None, after_id: int | None = None,
                     ) -> dict[str, Any]:
    """A page of the audit log (filtered, newest first, keyset-paged) and the chain check."""
    page = audit_log.audit_page(db, query, limit=limit, before_id=before_id, after_id=after_id)
    params = {**query.params(), "limit": str(limit)}
    older = (f"/admin/audit?{urlencode({**params, 'before_id': page.older_before_id})}"
             if page.older_before_id is not None else None)
    newer = (f"/admin/audit?{urlencode({**params, 'after_id': page.newer_after_id})}"
             if page.newer_after_id is not None else None)
    return {"entries": page.entries, "rows": audit_log.fold_repeated_reads(page.entries),
            "filter": query, "limit": limit,
            "older_url": older, "newer_url": newer,
            "newest_url": f"/admin/audit?{urlencode(params)}" if before_id or after_id else None,
            "page_max": audit_log.PAGE_MAX, "actions": audit_log.ACTIONS, "tab": "audit",
            "now": dt.datetime.now(dt.UTC)}
