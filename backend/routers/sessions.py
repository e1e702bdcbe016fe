"""Sessions and their step actions (the state machine of SPEC section 2), runs, tuning."""

from __future__ import annotations

from fastapi import APIRouter, BackgroundTasks, Request

from backend.auth import UserPrincipal
from backend.dbdeps import DbSession
from backend.deps import TherapySessionDep, TuningDep, audit_access
from backend.live import status_event
from backend.models import Run, TuningRecord
from backend.routers.views import session_out
from backend.schemas import (
    ChooseIn,
    CloseIn,
    FeedbackIn,
    Message,
    MotorPointIn,
    RhoIn,
    RhoOut,
    RunOut,
    RunPlanIn,
    SessionDetail,
    SessionGuide,
    SessionOut,
    SetupDefaults,
    SetupIn,
    TuningCompleteIn,
    TuningIn,
    TuningOut,
)
from backend.services import feedback, flows, modeling, pages, runs, sessions

router = APIRouter(prefix="/api/v1", tags=["sessions"])
STEP_ERRORS: dict[int | str, dict[str, object]] = {409: {"model": Message},
                                                   422: {"model": Message}}


@router.get("/sessions/{session_id}", response_model=SessionDetail)
def get_session(session: TherapySessionDep, principal: UserPrincipal,
                db: DbSession) -> SessionDetail:
    """A session, the step it is at, the setup defaults and what the wizard's pages show (the
    empirical set, the rho suggestion, the rest left)."""
    audit_access(db, principal, "read", "session", session.id, session.patient_id)
    defaults = SetupDefaults(**sessions.setup_defaults(db, session=session))
    return SessionDetail(**session_out(session).model_dump(), defaults=defaults,
                         guide=SessionGuide(**pages.session_guide(db, session=session)))


def _step(db: DbSession, principal: UserPrincipal, session_id: int, patient_id: int,
          step: str) -> None:
    audit_access(db, principal, "update", "session", session_id, patient_id, step=step)


@router.post("/sessions/{session_id}/setup", response_model=SessionOut, responses=STEP_ERRORS)
def setup(body: SetupIn, session: TherapySessionDep, principal: UserPrincipal,
          db: DbSession) -> SessionOut:
    """Step 1: stimulation settings and the device."""
    s = sessions.setup(db, session=session, **body.model_dump())
    _step(db, principal, s.id, s.patient_id, "setup")
    return session_out(s)


@router.post("/sessions/{session_id}/motor-point", response_model=SessionOut,
             responses=STEP_ERRORS)
def motor_point(body: MotorPointIn, session: TherapySessionDep, principal: UserPrincipal,
                db: DbSession) -> SessionOut:
    """Step 2: the motor point (offered again next session)."""
    s = sessions.record_motor_point(db, session=session, motor_point=body.model_dump())
    _step(db, principal, s.id, s.patient_id, "motor_point")
    return session_out(s)


@router.post("/sessions/{session_id}/rho", response_model=RhoOut, responses=STEP_ERRORS)
def rho(body: RhoIn, session: TherapySessionDep, principal: UserPrincipal, db: DbSession) -> RhoOut:
    """Step 3: rho_min, rho_max and the upper bound."""
    s, advice = sessions.set_rho(db, session=session, **body.model_dump())
    flows.rho_recorded(db, session=s)
    _step(db, principal, s.id, s.patient_id, "rho")
    return RhoOut(session=session_out(s), advice=advice)


@router.post("/sessions/{session_id}/identification/complete", response_model=SessionOut,
             responses=STEP_ERRORS)
def identification_complete(session: TherapySessionDep, principal: UserPrincipal,
                            db: DbSession) -> SessionOut:
    """Step 4 done (first session): the identification run is recorded."""
    s = sessions.complete_identification(db, session=session)
    _step(db, principal, s.id, s.patient_id, "identification")
    return session_out(s)


@router.post("/sessions/{session_id}/tuning/complete", response_model=SessionOut,
             responses=STEP_ERRORS)
def tuning_complete(body: TuningCompleteIn, session: TherapySessionDep, principal: UserPrincipal,
                    db: DbSession) -> SessionOut:
    """Steps 5-6 done: gains chosen."""
    s = sessions.complete_tuning(db, session=session, **body.model_dump())
    _step(db, principal, s.id, s.patient_id, "tuning")
    return session_out(s)


@router.post("/sessions/{session_id}/close", response_model=SessionOut, responses=STEP_ERRORS)
def close(body: CloseIn, session: TherapySessionDep, principal: UserPrincipal, db: DbSession,
          request: Request, background: BackgroundTasks) -> SessionOut:
    """Step 8: close the session; with ``abandon``, its unfinished runs are ended first
    (cancelled, or stopped with every stored sample: cause ``session_abandoned``)."""
    if body.abandon and session.state != "closed":
        for run in runs.end_session_runs(db, session_id=session.id, cause="session_abandoned"):
            flows.run_finalized(db, run=run)
            audit_access(db, principal, "update", "run", run.id, run.patient_id, step="end",
                         cause="session_abandoned")
            background.add_task(request.app.state.live.publish, run.id, status_event(run))
    s = sessions.close(db, session=session, abandon=body.abandon)
    flows.session_closed(db, session=s)
    _step(db, principal, s.id, s.patient_id, "close")
    return session_out(s)


@router.patch("/sessions/{session_id}/feedback", response_model=SessionOut)
def session_feedback(body: FeedbackIn, session: TherapySessionDep, principal: UserPrincipal,
                     db: DbSession) -> SessionOut:
    """The patient's comfort rating (0-10) and the clinician's notes of the session."""
    feedback.rate_session(session, comfort_0_10=body.comfort_0_10,
                          clinician_notes=body.clinician_notes)
    audit_access(db, principal, "update", "session", session.id, session.patient_id,
                 step="feedback")
    db.flush()
    return session_out(session)


@router.get("/sessions/{session_id}/runs", response_model=list[RunOut])
def list_runs(session: TherapySessionDep, principal: UserPrincipal, db: DbSession) -> list[Run]:
    """The session's runs."""
    audit_access(db, principal, "read", "run_list", session.id, session.patient_id)
    return runs.list_runs(db, session_id=session.id)


@router.post("/sessions/{session_id}/runs", response_model=RunOut, status_code=201,
             responses=STEP_ERRORS)
def plan_run(body: RunPlanIn, session: TherapySessionDep, principal: UserPrincipal,
             db: DbSession) -> Run:
    """Plan a run in the step that allows its kind; it starts only once confirmed."""
    assert principal.user is not None
    params = body.model_dump(exclude={"kind"})
    if body.gains is not None:
        params["gains"] = body.gains.model_dump()
    run = runs.plan_run(db, session=session, kind=body.kind, created_by_id=principal.user.id,
                        params=params, actor=principal.actor())
    audit_access(db, principal, "create", "run", run.id, run.patient_id, kind=run.kind)
    return run


def tuning_out(db: DbSession, tr: TuningRecord) -> TuningOut:
    """A tuning result as the API shows it, with the page's recommendation."""
    return TuningOut.model_validate(tr).model_copy(
        update={"recommendation": pages.tuning_recommendation(db, tr)})


@router.get("/sessions/{session_id}/tuning-results", response_model=list[TuningOut])
def list_tuning(session: TherapySessionDep, principal: UserPrincipal,
                db: DbSession) -> list[TuningOut]:
    """The session's tuning results, each with what the page recommends and why."""
    audit_access(db, principal, "read", "tuning_list", session.id, session.patient_id)
    return [tuning_out(db, tr) for tr in modeling.list_tuning_results(db, session_id=session.id)]


@router.post("/sessions/{session_id}/tuning-results", response_model=TuningOut,
             status_code=201, responses=STEP_ERRORS)
def create_tuning(body: TuningIn, session: TherapySessionDep, principal: UserPrincipal,
                  db: DbSession) -> TuningRecord:
    """Store ranked candidates of a tuner run for this session (workers do it directly)."""
    sessions.require_state(session, "tuning")
    tr = modeling.create_tuning_result(
        db, session=session, reference=body.reference,
        candidates=[c.model_dump() for c in body.candidates], settings=body.settings,
        model_version_id=body.model_version_id)
    audit_access(db, principal, "create", "tuning_result", tr.id, tr.patient_id)
    return tr


@router.get("/tuning-results/{tuning_id}", response_model=TuningOut)
def get_tuning(tuning: TuningDep, principal: UserPrincipal, db: DbSession) -> TuningOut:
    """A tuning result with its ranked candidates and the page's recommendation."""
    audit_access(db, principal, "read", "tuning_result", tuning.id, tuning.patient_id)
    return tuning_out(db, tuning)


@router.post("/tuning-results/{tuning_id}/choose", response_model=TuningOut,
             responses=STEP_ERRORS)
def choose(body: ChooseIn, tuning: TuningDep, principal: UserPrincipal,
           db: DbSession) -> TuningOut:
    """The clinician picks a candidate's gains for this reference."""
    assert principal.user is not None
    tr = modeling.choose_gains(db, tuning=tuning, user_id=principal.user.id,
                               candidate_index=body.candidate_index)
    audit_access(db, principal, "update", "tuning_result", tr.id, tr.patient_id,
                 chosen=body.candidate_index)
    return tuning_out(db, tr)
