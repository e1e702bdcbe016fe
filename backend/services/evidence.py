"""The Bayesian optimiser's evidence: a patient's stored controlled runs, and the clinic's.

A preparation job's parameters name the runs (:func:`evidence_params`, completed when the job
is queued, so the row says what the proposal rests on); the worker loads them
(:func:`load_evidence`) as :class:`nmes.bayes.platform.StoredRun` objects. Evidence runs are
the finished, non-voided controlled (or imported) runs of role tuned or empirical with their
gains and samples. The population prior is the clinic's **other patients of the same
condition**: it never crosses clinics (selected by the patient's clinic, and checked again
when loaded: a run of another clinic named in a job is refused).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.errors import InvalidError
from backend.models import Patient, Run, TherapySession
from backend.services import recording_store as store
from backend.states import RUN_FINISHED
from nmes.references import Reference

if TYPE_CHECKING:
    from nmes.bayes.platform import StoredRun

POPULATION_MAX_RUNS = 80
"""The newest runs per reference the population prior takes (the time of a proposal grows
with the runs; ``nmes bench bayes`` measures 80)."""


def _evidence_runs() -> Any:
    # nmes.bayes loads numba's compiled simulator: only when evidence is selected
    from nmes.bayes.platform import EVIDENCE_ROLES

    return select(Run).where(
        Run.kind.in_(("controlled", "imported")), Run.role.in_(EVIDENCE_ROLES),
        Run.reference.in_([r.value for r in Reference]), Run.status.in_(RUN_FINISHED),
        Run.n_samples > 0, Run.voided_at.is_(None), Run.alpha1.is_not(None),
        Run.alpha2.is_not(None), Run.ks.is_not(None), Run.beta.is_not(None))


def own_run_ids(db: Session, *, patient_id: int) -> list[int]:
    """Ids of the patient's evidence runs (module notes), oldest first."""
    return list(db.scalars(_evidence_runs().with_only_columns(Run.id)
                           .where(Run.patient_id == patient_id).order_by(Run.id)))


def population_run_ids(db: Session, *, patient: Patient,
                       max_runs: int = POPULATION_MAX_RUNS) -> list[int]:
    """Ids of the newest ``max_runs`` evidence runs per reference of the clinic's other
    patients of the same condition (never another clinic's), oldest first."""
    others = select(Patient.id).where(Patient.clinic_id == patient.clinic_id,
                                      Patient.condition == patient.condition,
                                      Patient.id != patient.id)
    out: list[int] = []
    for ref in Reference:
        out += db.scalars(_evidence_runs().with_only_columns(Run.id)
                          .where(Run.patient_id.in_(others), Run.reference == ref.value)
                          .order_by(Run.id.desc()).limit(max_runs))
    return sorted(out)


def evidence_params(db: Session, *, session: TherapySession, target: str) -> dict[str, Any]:
    """The ``bayes`` parameters of a preparation job: the runs it rests on and the index of
    the session the proposal is for (0-based: the next one for ``target "next"``)."""
    patient = session.patient
    return {"own_run_ids": own_run_ids(db, patient_id=patient.id),
            "population_run_ids": population_run_ids(db, patient=patient),
            "session_index": session.number if target == "next" else session.number - 1}


def load_evidence(db: Session, *, patient_id: int, own_ids: Sequence[int],
                  population_ids: Sequence[int]) -> tuple[list[StoredRun], list[StoredRun]]:
    """Load a job's evidence runs: (this patient's, the population's).

    Raises
    ------
    InvalidError
        If an own run is not an evidence run of the patient, or a population run not one of
        another patient of the same clinic and condition (a population never crosses clinics).
    """
    from nmes.bayes.platform import StoredRun

    patient = db.get(Patient, patient_id)
    if patient is None:
        raise InvalidError(f"patient {patient_id} does not exist")
    wanted = sorted(set(int(i) for i in own_ids) | set(int(i) for i in population_ids))
    rows = {r.id: r for r in db.scalars(_evidence_runs().where(Run.id.in_(wanted)))} \
        if wanted else {}
    owners = {p.id: p for p in db.scalars(select(Patient).where(
        Patient.id.in_({r.patient_id for r in rows.values()})))} if rows else {}
    own = [rows.get(int(i)) for i in own_ids]
    pop = [rows.get(int(i)) for i in population_ids]
    bad_own = [int(i) for i, r in zip(own_ids, own, strict=True)
               if r is None or r.patient_id != patient_id]
    bad_pop = [int(i) for i, r in zip(population_ids, pop, strict=True)
               if r is None or r.patient_id == patient_id
               or owners[r.patient_id].clinic_id != patient.clinic_id
               or owners[r.patient_id].condition != patient.condition]
    if bad_own:
        raise InvalidError(f"runs {bad_own} are not evidence runs of patient {patient_id}")
    if bad_pop:
        raise InvalidError(f"runs {bad_pop} are not runs of another patient of the same "
                           "clinic and condition")
    chosen = [r for r in own + pop if r is not None]
    numbers = dict(db.execute(select(TherapySession.id, TherapySession.number).where(
        TherapySession.id.in_({r.session_id for r in chosen if r.session_id}))).all()) \
        if chosen else {}
    cols = store.load_many(db, runs={r.id: list(r.columns or []) for r in chosen})

    def stored(r: Run) -> StoredRun:
        assert r.alpha1 is not None and r.alpha2 is not None and r.ks is not None \
            and r.beta is not None and r.reference is not None
        number = numbers.get(r.session_id or 0, 1)
        return StoredRun(store.to_recording(cols[r.id], name=f"run-{r.id}"), r.reference,
                         (r.alpha1, r.alpha2, r.ks, r.beta), max(0, number - 1),
                         float(r.pw_upper_us), float(r.duration_s), r.complete, r.stop_cause,
                         str(r.role), "" if r.patient_id == patient_id else f"p{r.patient_id}",
                         str(r.id))

    return ([stored(r) for r in own if r is not None],
            [stored(r) for r in pop if r is not None])
