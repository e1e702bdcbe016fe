"""Patients with past sessions, made through the backend's services and the virtual knee.

Runs go the device's way (plan, confirm, claim, start, chunks, finish), and the reactions of
:mod:`backend.services.flows` follow each change as the routers call them in the clinic; gains
"tuned" for earlier sessions are stored as an offline tuner would (ranked candidates, one
chosen), so seeding needs no worker.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from sqlalchemy.orm import Session

from backend.models import Patient, Run, TherapySession, User
from backend.services import accounts, exchange, flows, modeling, patients, runs, sessions
from nmes import paper
from nmes.control import RiseController
from nmes.plant import VirtualKnee
from nmes.protocols import ControlledRun, IdentificationRun, execute, run_rho_tests
from nmes.recordings import Recording, to_csv

CHUNK_SAMPLES = 2000
CONTROLLED_S = 10.0
"""Controlled runs are shortened (the default is 60 s) to keep the tests quick."""
PAPER_TUNED = paper.PAPER_TUNED_GAINS["healthy"]
PAPER_EMPIRICAL = paper.empirical_gains(1)


@dataclass
class Clinic:
    """A clinic with one clinician and one device."""

    clinic_id: int
    clinician_id: int
    device_id: int


@dataclass
class History:
    """What was stored for a patient: ids of runs by role."""

    patient_id: int
    session_ids: list[int] = field(default_factory=list)
    identification: list[int] = field(default_factory=list)
    tuned: list[int] = field(default_factory=list)
    empirical: list[int] = field(default_factory=list)
    imported_tuned: list[int] = field(default_factory=list)

    @property
    def training_runs(self) -> list[int]:
        """The runs a new model must be trained on (SPEC s. 2)."""
        return sorted(self.identification + self.tuned + self.imported_tuned)


def seed_clinic(db: Session, name: str = "Clinic W") -> Clinic:
    """A clinic, a clinician (cheap hash: no logins here) and a device."""
    clinic = accounts.create_clinic(db, name=name)
    clin = User(username=f"clin-{clinic.id}", password_hash="x", role="clinician",
                         clinic_id=clinic.id)
    db.add(clin)
    db.flush()
    device, _token = accounts.create_device(db, name=f"bridge {clinic.id}", clinic_id=clinic.id)
    return Clinic(clinic.id, clin.id, device.id)


def new_patient(db: Session, clinic: Clinic, code: str) -> Patient:
    """A healthy patient."""
    return patients.create_patient(db, clinic_id=clinic.clinic_id,
                                   fields={"code": code, "condition": "healthy"})


def upload(db: Session, run: Run, rec: Recording) -> Run:
    """Execute ``run`` as the bridge would: claim, start, chunks, finish."""
    claimed = runs.claim_next(db, device_id=run.device_id or 0)
    assert claimed is not None and claimed.id == run.id
    runs.mark_started(db, run=claimed)
    cols = {c: rec.column(c) for c in ("t_s", "ref_deg", "angle_deg", "pw_us")}
    n = len(rec)
    seqs = range(0, n, CHUNK_SAMPLES)
    for seq, start in enumerate(seqs):
        runs.ingest_chunk(db, run=claimed, seq=seq, columns={
            k: v[start:start + CHUNK_SAMPLES].tolist() for k, v in cols.items()})
        flows.run_finalized(db, run=claimed)
    runs.finish_run(db, run=claimed, report={"status": "completed", "n_chunks": len(seqs),
                                             "n_samples": n})
    flows.run_finalized(db, run=claimed)
    return runs.get_run(db, run_id=run.id)


def _session_start(db: Session, clinic: Clinic, patient: Patient, knee: VirtualKnee
                   ) -> TherapySession:
    s = sessions.create_session(db, patient=patient, clinician_id=clinic.clinician_id)
    sessions.setup(db, session=s, frequency_hz=25.0, current_ma=80.0, electrode="50x90 mm",
                   resting_angle_deg=0.0, device_id=clinic.device_id)
    sessions.record_motor_point(db, session=s, motor_point={"description": "vastus medialis"})
    rho, _ = run_rho_tests(knee, "healthy")
    sessions.set_rho(db, session=s, rho_min_us=rho.rho_min_us, rho_max_us=rho.rho_max_us)
    flows.rho_recorded(db, session=s)
    return s


def identification(db: Session, clinic: Clinic, session: TherapySession, knee: VirtualKnee,
                   history: History) -> Run:
    """Plan, run and store the identification run of ``session`` (first session)."""
    run = runs.plan_run(db, session=session, kind="identification",
                        created_by_id=clinic.clinician_id, params={"seed": 11})
    runs.confirm_run(db, run=run, user_id=clinic.clinician_id)
    assert run.rho_min_us is not None and run.rho_max_us is not None and run.seed is not None
    rec = execute(IdentificationRun(run.rho_min_us, run.rho_max_us, "healthy", run.seed,
                                    duration_s=run.duration_s), knee, name="identification")
    run = upload(db, run, rec)
    history.identification.append(run.id)
    return run


def _choose_offline_gains(db: Session, clinic: Clinic, session: TherapySession) -> None:
    for ref, gains in PAPER_TUNED.items():
        tr = modeling.create_tuning_result(
            db, session=session, reference=ref, settings={"optimizer": "offline"},
            candidates=[{"gains": dict(zip(("alpha1", "alpha2", "ks", "beta"), gains,
                                           strict=True)), "cost": 1.0}])
        modeling.choose_gains(db, tuning=tr, user_id=clinic.clinician_id, candidate_index=0)


def controlled(db: Session, clinic: Clinic, session: TherapySession, knee: VirtualKnee,
               reference: str, source: str, history: History) -> Run:
    """One controlled run with tuned (chosen) or empirical gains."""
    params: dict[str, Any] = {"reference": reference, "gains_source": source,
                              "duration_s": CONTROLLED_S}
    if source == "empirical":
        params["gains"] = dict(zip(("alpha1", "alpha2", "ks", "beta"), PAPER_EMPIRICAL,
                                   strict=True))
    run = runs.plan_run(db, session=session, kind="controlled",
                        created_by_id=clinic.clinician_id, params=params)
    runs.confirm_run(db, run=run, user_id=clinic.clinician_id)
    assert run.alpha1 is not None and run.alpha2 is not None and run.ks is not None
    assert run.beta is not None and run.pw0_us is not None
    ctl = RiseController(run.alpha1, run.alpha2, run.ks, run.beta, pw0_us=run.pw0_us,
                         pw_upper_us=run.pw_upper_us)
    rec = execute(ControlledRun(ctl, reference, "healthy", duration_s=run.duration_s), knee,
                  name=f"{source}-{reference}")
    knee.rest(60.0)
    run = upload(db, run, rec)
    (history.tuned if source == "tuned" else history.empirical).append(run.id)
    return run


def past_session(db: Session, clinic: Clinic, patient: Patient, knee: VirtualKnee,
                 history: History, *, close: bool = True) -> TherapySession:
    """A whole session: identification if first, tuned runs of both references and one
    empirical run, then closed (which queues the next session's preparation)."""
    s = _session_start(db, clinic, patient, knee)
    history.session_ids.append(s.id)
    if s.state == "identification":
        identification(db, clinic, s, knee, history)
        sessions.complete_identification(db, session=s)
    _choose_offline_gains(db, clinic, s)
    sessions.complete_tuning(db, session=s)
    controlled(db, clinic, s, knee, "sine", "tuned", history)
    controlled(db, clinic, s, knee, "step", "tuned", history)
    controlled(db, clinic, s, knee, "sine", "empirical", history)
    if close:
        sessions.close(db, session=s)
        flows.session_closed(db, session=s)
    knee.next_session()
    return s


def import_tuned_recording(db: Session, clinic: Clinic, patient: Patient, knee: VirtualKnee,
                           session_id: int | None, history: History) -> Run:
    """A tuned-gain sine run recorded elsewhere, imported from its CSV."""
    ctl = RiseController(*PAPER_TUNED["sine"], pw0_us=150.0, pw_upper_us=300.0)
    rec = execute(ControlledRun(ctl, "sine", "healthy", duration_s=CONTROLLED_S), knee)
    run = exchange.import_recording(db, patient=patient, csv_text=to_csv(rec),
                                    name="past-tuned-sine.csv", role="tuned", reference="sine",
                                    session_id=session_id, created_by_id=clinic.clinician_id)
    history.imported_tuned.append(run.id)
    return run


def patient_with_history(db: Session, clinic: Clinic, code: str, *, n_sessions: int = 3,
                         seed: int = 3) -> History:
    """A patient with ``n_sessions`` closed sessions and one imported tuned recording."""
    patient = new_patient(db, clinic, code)
    knee = VirtualKnee.from_preset("healthy", seed)
    history = History(patient_id=patient.id)
    for i in range(n_sessions):
        past_session(db, clinic, patient, knee, history, close=i < n_sessions - 1)
        if i == 0:
            import_tuned_recording(db, clinic, patient, knee, history.session_ids[0], history)
    last = db.get(TherapySession, history.session_ids[-1])
    assert last is not None
    sessions.close(db, session=last)
    flows.session_closed(db, session=last)
    return history
