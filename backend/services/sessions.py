"""A session as the state machine of SPEC section 2.

States, in order: ``setup`` -> ``motor_point`` -> ``rho_tests`` -> ``identification`` (first
session of a patient only) -> ``tuning`` -> ``controlled`` -> ``closed``. Each step action is
allowed in one state only; any other request gets 409 naming the step that comes next.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import exists, func, select
from sqlalchemy.orm import Session

from backend.db import get_or_404
from backend.errors import ConflictError, InvalidError
from backend.models import Device, Patient, Run, TherapySession, TuningRecord, utcnow
from backend.states import RUN_ACTIVE, RUN_FINISHED, SESSION_STEPS
from nmes.control import STIMULATOR_PW_LIMIT_US
from nmes.protocols import session_pw_upper_us

STATES = SESSION_STEPS
NEXT_ACTION = {
    "setup": "enter the stimulation settings (POST /api/v1/sessions/{id}/setup)",
    "motor_point": "record the motor point (POST /api/v1/sessions/{id}/motor-point)",
    "rho_tests": "run the rho tests and record rho_min/rho_max (POST /api/v1/sessions/{id}/rho)",
    "identification": "run the identification run, then POST /api/v1/sessions/{id}/"
                      "identification/complete",
    "tuning": "choose the tuned gains, then POST /api/v1/sessions/{id}/tuning/complete",
    "controlled": "run the controlled runs, then close (POST /api/v1/sessions/{id}/close)",
    "closed": "nothing: the session is closed",
}
DEFAULT_FREQUENCY_HZ = 25.0
DEFAULT_CURRENT_MA = {"healthy": 80.0, "sci": 120.0}
DEFAULT_ELECTRODE = "50x90 mm"
RHO_ADVICE_FRACTION = 0.9


def step_conflict(session: TherapySession, wanted: str) -> ConflictError:
    """The 409 for an action of state ``wanted`` while the session is elsewhere."""
    nxt = NEXT_ACTION[session.state].format(id=session.id)
    return ConflictError(f"session {session.id} is at step '{session.state}', not '{wanted}': "
                         f"next, {nxt}", state=session.state, next_step=session.state)


def require_state(session: TherapySession, state: str) -> None:
    """Raise the step 409 unless ``session`` is in ``state``."""
    if session.state != state:
        raise step_conflict(session, state)


def get_session(db: Session, *, session_id: int) -> TherapySession:
    """The session or 404."""
    return get_or_404(db, TherapySession, session_id, "session")


def list_sessions(db: Session, *, patient_id: int) -> list[TherapySession]:
    """A patient's sessions in order."""
    return list(db.scalars(select(TherapySession).where(TherapySession.patient_id == patient_id)
                           .order_by(TherapySession.number)))


def create_session(
    db: Session, *, patient: Patient, clinician_id: int | None,
    session_date: dt.date | None = None,
) -> TherapySession:
    """Open the next session of a patient (state ``setup``); 409 if one is still open."""
    open_one = db.scalar(select(TherapySession.id).where(
        TherapySession.patient_id == patient.id, TherapySession.state != "closed"))
    if open_one:
        raise ConflictError(f"session {open_one} of patient {patient.code} is still open: close it "
                            "first", session_id=open_one)
    number = (db.scalar(select(func.max(TherapySession.number))
                        .where(TherapySession.patient_id == patient.id)) or 0) + 1
    session = TherapySession(patient_id=patient.id, number=number, clinician_id=clinician_id,
                             session_date=session_date or utcnow().date())
    db.add(session)
    db.flush()
    return session


def previous_motor_point(db: Session, *, patient_id: int, before_number: int) -> Any:
    """The motor point stored in the patient's latest earlier session, or None."""
    return db.scalar(select(TherapySession.motor_point).where(
        TherapySession.patient_id == patient_id, TherapySession.number < before_number,
        TherapySession.motor_point.is_not(None)).order_by(TherapySession.number.desc()).limit(1))


def setup_defaults(db: Session, *, session: TherapySession) -> dict[str, Any]:
    """What the setup form offers: the settings of the patient's last set-up session (so a
    later session starts where the last one ended), else the SPEC defaults; the motor point of
    the last session. ``from_session`` names the session the values come from (None: SPEC)."""
    last = db.scalar(select(TherapySession).where(
        TherapySession.patient_id == session.patient_id,
        TherapySession.number < session.number, TherapySession.current_ma.is_not(None))
        .order_by(TherapySession.number.desc()).limit(1))
    spec = {"frequency_hz": DEFAULT_FREQUENCY_HZ,
            "current_ma": DEFAULT_CURRENT_MA[session.patient.condition],
            "electrode": DEFAULT_ELECTRODE, "resting_angle_deg": 0.0, "device_id": None}
    if last is not None:
        spec.update({k: v for k, v in (
            ("frequency_hz", last.frequency_hz), ("current_ma", last.current_ma),
            ("electrode", last.electrode), ("resting_angle_deg", last.resting_angle_deg),
            ("device_id", last.device_id)) if v is not None})
    return {
        **spec, "from_session": last.number if last is not None else None,
        "spec_current_ma": DEFAULT_CURRENT_MA[session.patient.condition],
        "previous_motor_point": previous_motor_point(db, patient_id=session.patient_id,
                                                     before_number=session.number),
        "needs_identification": needs_identification(db, patient_id=session.patient_id),
    }


def setup(
    db: Session, *, session: TherapySession, frequency_hz: float, current_ma: float,
    electrode: str, resting_angle_deg: float, device_id: int,
) -> TherapySession:
    """Step 1: stimulation settings and the device that will run this session."""
    require_state(session, "setup")
    device = db.get(Device, device_id)
    if device is None or device.clinic_id != session.patient.clinic_id:
        raise InvalidError(f"device {device_id} is not a device of the patient's clinic")
    if device.revoked_at is not None:
        raise InvalidError(f"device {device_id} is revoked")
    session.frequency_hz, session.current_ma = frequency_hz, current_ma
    session.electrode, session.resting_angle_deg = electrode, resting_angle_deg
    session.device_id = device.id
    session.state = "motor_point"
    db.flush()
    return session


def record_motor_point(db: Session, *, session: TherapySession,
                       motor_point: dict[str, Any]) -> TherapySession:
    """Step 2: where the electrodes go (stored, offered again next session)."""
    require_state(session, "motor_point")
    session.motor_point = motor_point
    session.state = "rho_tests"
    db.flush()
    return session


def needs_identification(db: Session, *, patient_id: int) -> bool:
    """Whether the patient has no identification data yet (first session, SPEC s. 2)."""
    return not db.scalar(select(exists().where(
        Run.patient_id == patient_id, Run.role == "identification",
        Run.status.in_(RUN_FINISHED), Run.n_samples > 0)))


def require_no_active_run(db: Session, session: TherapySession, action: str) -> None:
    """The one "no active run" guard: 409 naming the run if one of the session is not over.

    ``action`` completes the message ("... before you <action>").
    """
    active = db.scalar(select(Run.id).where(Run.session_id == session.id,
                                            Run.status.in_(RUN_ACTIVE)).limit(1))
    if active:
        raise ConflictError(f"run {active} of session {session.id} is not finished: stop or finish "
                            f"it before you {action}", run_id=active)


def set_rho(
    db: Session, *, session: TherapySession, rho_min_us: float, rho_max_us: float,
    pw_upper_us: float | None = None,
) -> tuple[TherapySession, str | None]:
    """Step 3: rho_min, rho_max and the upper bound of the PW; returns an advice.

    The bound defaults to :func:`nmes.protocols.session_pw_upper_us` of rho_max (the one rule
    of the study, the demo and the command line); a bound the clinician sets (lower, for
    comfort) is stored as given and is what the tuning and the controlled runs use.

    The advice is set when rho_max comes near the stimulator limit: raise the current.
    """
    require_state(session, "rho_tests")
    require_no_active_run(db, session, "record the rho values")
    if not 0 < rho_min_us < rho_max_us <= STIMULATOR_PW_LIMIT_US:
        raise InvalidError(f"need 0 < rho_min_us < rho_max_us <= {STIMULATOR_PW_LIMIT_US:g}, got "
                           f"{rho_min_us:g} and {rho_max_us:g}")
    upper = session_pw_upper_us(rho_max_us) if pw_upper_us is None else pw_upper_us
    if not rho_min_us < upper <= STIMULATOR_PW_LIMIT_US:
        raise InvalidError(f"pw_upper_us must be in (rho_min_us, {STIMULATOR_PW_LIMIT_US:g}], "
                           f"got {upper:g}")
    session.rho_min_us, session.rho_max_us, session.pw_upper_us = rho_min_us, rho_max_us, upper
    first = needs_identification(db, patient_id=session.patient_id)
    session.state = "identification" if first else "tuning"
    db.flush()
    advice = None
    if rho_max_us >= RHO_ADVICE_FRACTION * STIMULATOR_PW_LIMIT_US:
        advice = (f"rho_max = {rho_max_us:g} us is close to the stimulator limit "
                  f"({STIMULATOR_PW_LIMIT_US:g} us): consider raising the current")
    return session, advice


def complete_identification(db: Session, *, session: TherapySession) -> TherapySession:
    """Step 4 done: needs a finished identification run of this session with samples."""
    require_state(session, "identification")
    done = db.scalar(select(exists().where(
        Run.session_id == session.id, Run.kind == "identification",
        Run.status.in_(RUN_FINISHED), Run.n_samples > 0)))
    if not done:
        raise ConflictError(f"session {session.id} has no finished identification run yet: plan, "
                       "confirm and run one first", state=session.state, next_step="identification")
    session.state = "tuning"
    db.flush()
    return session


def complete_tuning(db: Session, *, session: TherapySession,
                    allow_without_tuned_gains: bool = False) -> TherapySession:
    """Steps 5-6 done: needs gains chosen for at least one reference, unless overridden."""
    require_state(session, "tuning")
    chosen = db.scalar(select(exists().where(TuningRecord.session_id == session.id,
                                             TuningRecord.chosen_gains.is_not(None))))
    if not chosen and not allow_without_tuned_gains:
        raise ConflictError(f"session {session.id}: no tuned gains chosen yet; choose a candidate "
                            "(POST /api/v1/tuning-results/{id}/choose) or pass "
                            "allow_without_tuned_gains=true to run empirical gains only",
                            state=session.state, next_step="tuning")
    session.state = "controlled"
    db.flush()
    return session


def close(db: Session, *, session: TherapySession, abandon: bool = False) -> TherapySession:
    """Step 8: close the session (from ``controlled``, or any step with ``abandon``)."""
    if session.state == "closed":
        raise step_conflict(session, "controlled")
    if not abandon:
        require_state(session, "controlled")
    require_no_active_run(db, session, "close the session")
    session.state = "closed"
    session.closed_at = utcnow()
    db.flush()
    return session
