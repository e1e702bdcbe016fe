"""The demo clinic: an admin, a clinician, a simulated chair and virtual patients with a history.

The patients' past sessions are not made up: each is one run of the paper's per-session
pipeline on a virtual knee (:func:`nmes.study.run_study`: rho tests, identification, NARX
model, IGA, four controlled runs), and is stored through the same services the platform uses,
following the session state machine (setup -> motor point -> rho tests -> identification ->
tuning -> controlled -> closed). Every run keeps its real recording (chunks), the model versions
their lineage, the tuning results their ranked candidates with the clinician's choice, so the
history pages show what a clinic would have after those sessions.

To stay quick (seconds, two processes) the pipeline runs at a modest size: the protocol's run
lengths, but a smaller network trained for fewer epochs (:data:`DEMO_IDENTIFICATION`) and no
current-only comparison. The sessions are dated in the past, at least two days apart.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import audit
from backend.models import (
    Clinic,
    Device,
    Patient,
    Run,
    TherapySession,
    TuningRecord,
    User,
)
from backend.services import accounts, flows, modeling, runs, sessions
from backend.services import patients as patient_service
from backend.services import recording_store as store
from nmes import paper
from nmes.control import STIMULATOR_PW_LIMIT_US
from nmes.identification import IdentificationConfig, resolve_config
from nmes.recordings import Recording
from nmes.study import SessionOptions, SessionOutcome, SubjectSpec, run_study
from nmes.study.cohort import session_seeds
from nmes.study.session import REFERENCES, ROLE_IDENTIFICATION, ROLE_RHO_TEST
from nmes.tuning import TuningResult

DEMO_CLINIC = "Demo clinic"
ADMIN_USERNAME, ADMIN_PASSWORD = "admin", "demo-admin-password"
CLINICIAN_USERNAME, CLINICIAN_PASSWORD = "clinician", "demo-clinician-password"
DEVICE_NAME = "Chair 1 (simulated)"
SEED_ACTOR = audit.Actor(kind="system", id=None, name="demo seed")
REST_AFTER_RHO_STEP_S = 60.0
REST_AFTER_RUN_S = paper.REST_BETWEEN_RUNS_S
SESSION_START = dt.time(9, 0, tzinfo=dt.UTC)

DEMO_IDENTIFICATION: IdentificationConfig = replace(
    resolve_config("default"), name="demo", hidden_units=16, max_epochs=8)
"""The default (free-run) configuration with a smaller network and fewer epochs: trains in
about a second per session; the workers still train new models with ``NMES_TRAINING_CONFIG``."""

DEMO_OPTIONS = SessionOptions(identification_config=DEMO_IDENTIFICATION,
                              compare_current_only=False, twins=False)


@dataclass(frozen=True)
class DemoPatient:
    """A virtual patient of the demo: paper-style code, condition, past sessions, individual."""

    code: str
    condition: str
    sessions: int
    seed: int
    fields: dict[str, Any] = field(default_factory=dict)

    def spec(self) -> SubjectSpec:
        """The subject of the in-silico pipeline (same code, condition and individual)."""
        return SubjectSpec(self.code, self.condition, self.sessions, self.seed)


DEMO_PATIENTS: tuple[DemoPatient, ...] = (
    DemoPatient("H1", "healthy", 3, seed=1,
                fields={"birth_year": 1994, "sex": "female",
                        "notes": "Virtual healthy volunteer (demo)."}),
    DemoPatient("H2", "healthy", 2, seed=2,
                fields={"birth_year": 1988, "sex": "male",
                        "notes": "Virtual healthy volunteer (demo)."}),
    DemoPatient("P1", "sci", 1, seed=8,
                fields={"birth_year": 1979, "sex": "male", "injury_level": "T10",
                        "ais_grade": "A", "injury_date": dt.date(2019, 5, 14),
                        "notes": "Virtual person with SCI (demo); the simulated chair has "
                                 "this knee."}),
    DemoPatient("P2", "sci", 0, seed=9,
                fields={"birth_year": 1985, "sex": "female", "injury_level": "T6",
                        "ais_grade": "B", "notes": "Virtual person with SCI (demo): no session "
                                                   "yet."}),
)
"""H1 and H2 with several sessions (first-session and later-session pipeline), P1 with one, P2
new. The simulated chair of ``nmes demo`` is P1's knee (:data:`BRIDGE_PATIENT`)."""
BRIDGE_PATIENT = DEMO_PATIENTS[2]


@dataclass(frozen=True)
class DemoSeed:
    """What the seeding created (ids) and the device token the simulated bridge uses."""

    clinic_id: int
    admin_id: int
    clinician_id: int
    device_id: int
    device_token: str
    patient_ids: dict[str, int]
    closed_session_ids: dict[str, int]
    """The newest closed session of each patient that has one."""


def simulate_histories(
    patients: Sequence[DemoPatient] = DEMO_PATIENTS, *, options: SessionOptions = DEMO_OPTIONS,
    workers: int | None = None,
) -> dict[str, list[SessionOutcome]]:
    """The past sessions of each patient, from the in-silico pipeline (process pool)."""
    subjects = [p.spec() for p in patients if p.sessions > 0]
    if not subjects:
        return {}
    return dict(run_study(subjects, workers=workers, options=options).results)


@dataclass(frozen=True)
class DemoAccounts:
    """The demo clinic's ids and the chair's token: what the demo serves before its patients."""

    clinic_id: int
    admin_id: int
    clinician_id: int
    device_id: int
    device_token: str


def find_demo_clinic(db: Session) -> Clinic | None:
    """The demo clinic if this database was seeded already (with or without its patients)."""
    return db.scalar(select(Clinic).where(Clinic.name == DEMO_CLINIC))


def has_patients(db: Session, *, clinic: Clinic) -> bool:
    """Whether the demo patients were stored (the histories are seeded after the accounts)."""
    return db.scalar(select(Patient.id).where(Patient.clinic_id == clinic.id).limit(1)) is not None


def seed_accounts(db: Session) -> DemoAccounts:
    """The demo clinic, its admin and clinician and the simulated chair (caller commits): all
    the login page needs, in well under a second; :func:`seed_patients` follows."""
    users = accounts.seed_clinic(db, clinic_name=DEMO_CLINIC, admin_username=ADMIN_USERNAME,
                                 admin_password=ADMIN_PASSWORD,
                                 clinician_username=CLINICIAN_USERNAME,
                                 clinician_password=CLINICIAN_PASSWORD)
    users.admin.full_name, users.clinician.full_name = "Ada Admin", "Carla Clinician"
    device, token = accounts.create_device(db, name=DEVICE_NAME, clinic_id=users.clinic.id)
    db.flush()
    return DemoAccounts(clinic_id=users.clinic.id, admin_id=users.admin.id,
                        clinician_id=users.clinician.id, device_id=device.id,
                        device_token=token)


def seed_patients(
    db: Session, *, accounts_: DemoAccounts, histories: dict[str, list[SessionOutcome]],
    patients: Sequence[DemoPatient] = DEMO_PATIENTS, today: dt.date | None = None,
) -> DemoSeed:
    """Store the demo patients with their histories in the demo clinic (caller commits).

    ``histories`` are :func:`simulate_histories`' outcomes by patient code; the last session
    of every patient lies two days before ``today``.
    """
    acc = accounts_
    today = today or dt.datetime.now(dt.UTC).date()
    patient_ids, closed = {}, {}
    for demo in patients:
        outcomes = histories.get(demo.code, [])
        if len(outcomes) != demo.sessions:
            raise ValueError(f"{demo.code}: {demo.sessions} sessions expected, "
                             f"{len(outcomes)} simulated")
        first_day = today - dt.timedelta(days=2 + sum(o.days_since_previous or 0
                                                     for o in outcomes))
        patient = patient_service.create_patient(db, clinic_id=acc.clinic_id, fields={
            "code": demo.code, "condition": demo.condition, **demo.fields})
        patient.created_at = _at(first_day - dt.timedelta(days=7), 0.0)
        stored = store_history(db, patient=patient, outcomes=outcomes, seed=demo.seed,
                               clinician_id=acc.clinician_id, device_id=acc.device_id,
                               first_day=first_day)
        audit.record(db, actor=SEED_ACTOR, action="create", resource="patient",
                     resource_id=patient.id, patient_id=patient.id,
                     detail={"sessions": len(stored), "source": "nmes.study pipeline"})
        patient_ids[demo.code] = patient.id
        if stored:
            closed[demo.code] = stored[-1].id
    db.flush()
    return DemoSeed(clinic_id=acc.clinic_id, admin_id=acc.admin_id,
                    clinician_id=acc.clinician_id, device_id=acc.device_id,
                    device_token=acc.device_token, patient_ids=patient_ids,
                    closed_session_ids=closed)


def accounts_of(db: Session, *, clinic: Clinic) -> DemoAccounts:
    """The demo accounts of a clinic made by :func:`seed_accounts` (token not recoverable)."""
    by_name = {u.username: u for u in db.scalars(select(User).where(
        User.username.in_((ADMIN_USERNAME, CLINICIAN_USERNAME))))}
    device = db.scalar(select(Device).where(Device.clinic_id == clinic.id,
                                            Device.name == DEVICE_NAME))
    if device is None or ADMIN_USERNAME not in by_name or CLINICIAN_USERNAME not in by_name:
        raise ValueError(f"the demo clinic {clinic.name!r} lacks its accounts or chair")
    return DemoAccounts(clinic_id=clinic.id, admin_id=by_name[ADMIN_USERNAME].id,
                        clinician_id=by_name[CLINICIAN_USERNAME].id, device_id=device.id,
                        device_token="")


def renew_device_token(db: Session, *, clinic: Clinic) -> tuple[int, str]:
    """A new token for the demo chair of an already seeded database (tokens are stored
    hashed, so a restarted demo cannot reuse the old one); (device id, token)."""
    device = db.scalar(select(Device).where(Device.clinic_id == clinic.id,
                                            Device.name == DEVICE_NAME))
    if device is None:  # deleted by hand: a new chair
        device, token = accounts.create_device(db, name=DEVICE_NAME, clinic_id=clinic.id)
    else:  # also un-revokes it
        device, token = accounts.rotate_device_token(db, device_id=device.id)
    return device.id, token


# --- one patient's history ---------------------------------------------------------------------

class _Clock:
    """Wall-clock time through a session day: runs and rests advance it."""

    def __init__(self, day: dt.date) -> None:
        self.now = dt.datetime.combine(day, SESSION_START)

    def advance(self, seconds: float) -> dt.datetime:
        self.now += dt.timedelta(seconds=seconds)
        return self.now


def _at(day: dt.date, seconds: float) -> dt.datetime:
    return dt.datetime.combine(day, SESSION_START) + dt.timedelta(seconds=seconds)


def store_history(
    db: Session, *, patient: Patient, outcomes: Sequence[SessionOutcome], seed: int,
    clinician_id: int, device_id: int, first_day: dt.date,
) -> list[TherapySession]:
    """Store simulated sessions of ``patient`` in order, each as a closed session.

    ``seed`` is the individual the outcomes were simulated with (the identification run's
    seed derives from it, as in the pipeline).

    The model of session k is stored with its real lineage: session 1's identification run,
    then every tuned-gain run of the earlier sessions (as the pipeline trained it).
    """
    stored: list[TherapySession] = []
    training_ids: list[int] = []
    day = first_day
    for outcome in outcomes:
        day += dt.timedelta(days=outcome.days_since_previous or 0)
        session, new_training = _store_session(db, patient, outcome, seed=seed,
                                               clinician_id=clinician_id, device_id=device_id,
                                               day=day, past_training_ids=training_ids)
        training_ids += new_training
        stored.append(session)
    return stored


def _store_session(
    db: Session, patient: Patient, outcome: SessionOutcome, *, seed: int, clinician_id: int,
    device_id: int, day: dt.date, past_training_ids: list[int],
) -> tuple[TherapySession, list[int]]:
    s = sessions.create_session(db, patient=patient, clinician_id=clinician_id,
                                session_date=day)
    s.created_at = _at(day, 0.0)
    sessions.setup(db, session=s, frequency_hz=sessions.DEFAULT_FREQUENCY_HZ,
                   current_ma=sessions.DEFAULT_CURRENT_MA[patient.condition],
                   electrode=sessions.DEFAULT_ELECTRODE, resting_angle_deg=0.0,
                   device_id=device_id)
    sessions.record_motor_point(db, session=s, motor_point={
        "description": "rectus femoris, lowest motor threshold found by the pen electrode",
        "x_mm": 40.0, "y_mm": 95.0, "threshold_ma": 18.0 + 2.0 * outcome.session_index})
    clock = _Clock(day)
    clock.advance(600.0)  # set-up and motor point search
    store_rho_tests(db, s, outcome, clinician_id=clinician_id, clock=clock)
    rho_max_us = min(outcome.rho.rho_max_us, STIMULATOR_PW_LIMIT_US)
    sessions.set_rho(db, session=s, rho_min_us=outcome.rho.rho_min_us, rho_max_us=rho_max_us,
                     pw_upper_us=max(min(outcome.pw_upper_us, STIMULATOR_PW_LIMIT_US),
                                     rho_max_us))
    flows.rho_recorded(db, session=s)
    new_training: list[int] = []
    ident = [r.recording for r in outcome.recordings if r.role == ROLE_IDENTIFICATION]
    if s.state == "identification":
        ident_seed = session_seeds(seed, outcome.session_index)["identification"]
        run = runs.plan_run(db, session=s, kind="identification", created_by_id=clinician_id,
                            params={"duration_s": ident[0].duration_s, "seed": ident_seed})
        _complete(db, run, ident[0], clinician_id=clinician_id, clock=clock,
                  rest_s=REST_AFTER_RUN_S)
        sessions.complete_identification(db, session=s)
        new_training.append(run.id)
    model = modeling.store_model(db, patient_id=patient.id, trained=outcome.model,
                                 run_ids=past_training_ids or new_training, job_id=None,
                                 actor=SEED_ACTOR)
    model.created_at = clock.now
    tunings = {ref: store_tuning(db, session=s, reference=ref, result=outcome.tuning[ref],
                                 model_version_id=model.id, clinician_id=clinician_id,
                                 at=clock.advance(60.0))
               for ref in REFERENCES}
    sessions.complete_tuning(db, session=s)
    for r in outcome.runs:
        params: dict[str, Any] = {"reference": r.reference, "gains_source": r.gain_set,
                                  "duration_s": r.recording.duration_s}
        if r.gain_set == "tuned":
            params["tuning_result_id"] = tunings[r.reference].id
        else:
            params["gains"] = dict(zip(("alpha1", "alpha2", "ks", "beta"), r.gains.as_tuple(),
                                       strict=True))
        run = runs.plan_run(db, session=s, kind="controlled", created_by_id=clinician_id,
                            params=params)
        _complete(db, run, r.recording, clinician_id=clinician_id, clock=clock,
                  rest_s=REST_AFTER_RUN_S)
        if r.gain_set == "tuned":
            new_training.append(run.id)
    sessions.close(db, session=s)
    s.closed_at = clock.advance(300.0)
    db.flush()
    return s, new_training


def store_rho_tests(db: Session, s: TherapySession, outcome: SessionOutcome, *,
                    clinician_id: int, clock: _Clock) -> list[Run]:
    """One single-step rho test run per step of the session's rho search."""
    recordings = [r.recording for r in outcome.recordings if r.role == ROLE_RHO_TEST]
    stored = []
    for rec, (pw_us, angle_deg) in zip(recordings, outcome.rho.points, strict=True):
        run = runs.plan_run(db, session=s, kind="rho_test", created_by_id=clinician_id,
                            params={"mode": "single", "pw_us": float(pw_us),
                                    "duration_s": rec.duration_s,
                                    "pw_upper_us": STIMULATOR_PW_LIMIT_US})
        run.rho_result = {"steps": [{"pw_us": float(pw_us), "angle_deg": float(angle_deg)}]}
        stored.append(_complete(db, run, rec, clinician_id=clinician_id, clock=clock,
                                rest_s=REST_AFTER_RHO_STEP_S))
    return stored


def _complete(db: Session, run: Run, rec: Recording, *, clinician_id: int, clock: _Clock,
              rest_s: float) -> Run:
    """A planned run as if the chair had run it: confirmed, recorded, finished, metrics."""
    run.confirmed_by_id = clinician_id
    run.created_at = run.confirmed_at = run.claimed_at = run.started_at = clock.now
    run.ts_s = rec.ts_s or run.ts_s
    store_recording(db, run, rec)
    run.status, run.finish_report = "completed", {
        "status": "completed", "n_chunks": run.n_chunks, "n_samples": run.n_samples,
        "source": "in-silico pipeline (nmes.study)"}
    run.ended_at = run.finished_at = clock.advance(rec.duration_s)
    run.metrics = runs.compute_metrics(db, run=run)
    clock.advance(rest_s)
    db.flush()
    return run


def store_recording(db: Session, run: Run, rec: Recording) -> None:
    """Store a whole recording as the run's chunks, the device API's way: the run is running
    on the chair and each chunk (the device API's size) goes through ``runs.ingest_chunk``."""
    run.status = "running"
    db.flush()  # ingest_chunk re-reads the run under its lock
    cols = {c: rec.column(c) for c in rec.columns()}
    size = store.MAX_CHUNK_SAMPLES
    for seq, start in enumerate(range(0, len(rec), size)):
        runs.ingest_chunk(db, run=run, seq=seq,
                          columns={c: v[start:start + size].tolist() for c, v in cols.items()})


def store_tuning(db: Session, *, session: TherapySession, reference: str, result: TuningResult,
                 model_version_id: int, clinician_id: int, at: dt.datetime) -> TuningRecord:
    """The IGA's ranked candidates; the clinician took the top-ranked one (as in the study)."""
    candidates, settings = modeling.tuning_json(result)
    tr = modeling.create_tuning_result(db, session=session, reference=reference,
                                       candidates=candidates, settings=settings,
                                       model_version_id=model_version_id)
    modeling.choose_gains(db, tuning=tr, user_id=clinician_id, candidate_index=0)
    tr.created_at, tr.chosen_at = at, at + dt.timedelta(seconds=30)
    return tr
