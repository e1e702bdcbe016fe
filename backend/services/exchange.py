"""Import of past recordings (CSV, SPEC s. 9) and export of a patient (zip, FHIR bundle)."""

from __future__ import annotations

import io
import json
import zipfile
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.errors import InvalidError
from backend.models import (
    Device,
    ModelVersion,
    Patient,
    Run,
    RunChunk,
    TherapySession,
    TuningRecord,
    utcnow,
)
from backend.services import recording_store as store
from backend.services.runs import compute_metrics
from nmes.control import STIMULATOR_PW_LIMIT_US
from nmes.paper import CONTROL_TS_S, OPEN_LOOP_TS_S
from nmes.recordings import Recording, RecordingError, parse_csv, to_csv

FHIR_VERSION = "4.3.0"
"""fhir.resources 8 ships R5, R4B and STU3; R4B's Patient, Device, Observation and
SampledData have the R4 structure."""


IMPORT_MIN_SAMPLES = 50
IMPORT_MIN_DURATION_S = 2.0
IMPORT_MAX_DURATION_S = 600.0
"""The longest run the API plans (``RunPlanIn.duration_s``)."""
IMPORT_TS_RANGE_S = (0.9 * CONTROL_TS_S, 1.1 * OPEN_LOOP_TS_S)
"""Sample steps of the protocols: 5 ms controlled runs to 20 ms open-loop runs (+-10 %)."""
MAX_GAP_STEPS = 5.0
ANGLE_LIMIT_DEG = 180.0


def check_import(rec: Recording) -> None:
    """Refuse what a bridge could not have recorded; the message names the file line.

    Like a device's chunks: time from 0, sampling within the protocols' (median step between
    the controlled and the open-loop period, no gap over 5 steps), enough samples, a duration
    the API would plan, PW within the stimulator's range and plausible angles.
    """
    line = rec.lines or list(range(2, len(rec) + 2))
    if len(rec) < IMPORT_MIN_SAMPLES:
        raise InvalidError(f"line {line[-1]}: {len(rec)} samples; an import needs at least "
                           f"{IMPORT_MIN_SAMPLES}")
    t = rec.t_s
    if t[0] < 0:
        raise InvalidError(f"line {line[0]}: t_s={t[0]:g} is negative: t_s starts at or after 0")
    if t[-1] > IMPORT_MAX_DURATION_S:
        k = int(np.argmax(t > IMPORT_MAX_DURATION_S))
        raise InvalidError(f"line {line[k]}: t_s={t[k]:g} s is beyond the longest run "
                           f"({IMPORT_MAX_DURATION_S:g} s)")
    if t[-1] - t[0] < IMPORT_MIN_DURATION_S:
        raise InvalidError(f"line {line[-1]}: the recording lasts {t[-1] - t[0]:g} s; an import "
                           f"needs at least {IMPORT_MIN_DURATION_S:g} s")
    steps = np.diff(t)
    ts = float(np.median(steps))
    lo, hi = IMPORT_TS_RANGE_S
    if not lo <= ts <= hi:
        raise InvalidError(f"line {line[1]}: sample step {ts * 1000:g} ms (median) is outside "
                           f"the protocols' {lo * 1000:g}-{hi * 1000:g} ms")
    gaps = np.flatnonzero(steps > MAX_GAP_STEPS * ts)
    if gaps.size:
        k = int(gaps[0]) + 1
        raise InvalidError(f"line {line[k]}: a gap of {steps[k - 1]:g} s after t_s="
                           f"{t[k - 1]:g} (more than {MAX_GAP_STEPS:g} sample steps)")
    bad_pw = np.flatnonzero((rec.pw_us < 0) | (rec.pw_us > STIMULATOR_PW_LIMIT_US))
    if bad_pw.size:
        k = int(bad_pw[0])
        raise InvalidError(f"line {line[k]}: pw_us={rec.pw_us[k]:g} is outside "
                           f"[0, {STIMULATOR_PW_LIMIT_US:g}] us")
    for name in ("ref_deg", "angle_deg"):
        bad = np.flatnonzero(np.abs(rec.column(name)) > ANGLE_LIMIT_DEG)
        if bad.size:
            k = int(bad[0])
            raise InvalidError(f"line {line[k]}: {name}={rec.column(name)[k]:g} is outside "
                               f"[-{ANGLE_LIMIT_DEG:g}, {ANGLE_LIMIT_DEG:g}] deg")


def import_recording(
    db: Session, *, patient: Patient, csv_text: str, name: str, role: str,
    reference: str | None, session_id: int | None, created_by_id: int | None,
) -> Run:
    """Store a past recording as a run of kind ``imported`` (training data if tuned/ident.)."""
    try:
        rec = parse_csv(csv_text, name=name)
        check_import(rec)
    except (RecordingError, InvalidError) as exc:
        raise InvalidError(f"{name or 'CSV'}: {exc}") from None
    if session_id is not None:
        s = db.get(TherapySession, session_id)
        if s is None or s.patient_id != patient.id:
            raise InvalidError(f"session {session_id} is not a session of patient {patient.code}")
    pw_upper = float(max(rec.pw_us.max(), 0.0))
    if role in ("tuned", "empirical") and reference is None:
        reference = "step" if float(np.ptp(rec.ref_deg)) < 1e-6 else "sine"
    run = Run(patient_id=patient.id, session_id=session_id, kind="imported", role=role,
              reference=reference, gains_source=role if role != "identification" else None,
              pw_upper_us=max(pw_upper, 1.0), duration_s=rec.duration_s,
              ts_s=rec.ts_s or 0.0, status="completed", source_name=name[:200] or None,
              created_by_id=created_by_id, finished_at=utcnow())
    db.add(run)
    db.flush()
    _store_recording(db, run, rec)
    run.metrics = compute_metrics(db, run=run)
    db.flush()
    return run


def _store_recording(db: Session, run: Run, rec: Recording) -> None:
    cols = {c: rec.column(c) for c in rec.columns()}
    n = len(rec)
    size = store.MAX_CHUNK_SAMPLES
    for seq, start in enumerate(range(0, n, size)):
        part = {c: v[start:start + size] for c, v in cols.items()}
        chunk = store.pack(store.validate_columns(part, pw_upper_us=run.pw_upper_us,
                                                  max_samples=size))
        db.add(RunChunk(run_id=run.id, seq=seq, n_samples=chunk.n_samples, t0_s=chunk.t0_s,
                        t1_s=chunk.t1_s, data=chunk.data, digest=chunk.digest))
        run.columns = chunk.columns
    run.n_chunks, run.n_samples = -(-n // size), n
    db.flush()


def _row(obj: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    return {c.key: getattr(obj, c.key) for c in obj.__table__.columns if c.key not in skip}


def patient_record(db: Session, *, patient: Patient) -> dict[str, Any]:
    """Everything stored about a patient except samples and weights, as JSON-ready data."""
    sessions = db.scalars(select(TherapySession).where(TherapySession.patient_id == patient.id)
                          .order_by(TherapySession.number)).all()
    runs = db.scalars(select(Run).where(Run.patient_id == patient.id).order_by(Run.id)).all()
    models = db.scalars(select(ModelVersion).where(ModelVersion.patient_id == patient.id)).all()
    tunings = db.scalars(select(TuningRecord).where(TuningRecord.patient_id == patient.id)).all()
    return {
        "format": "nmes-patient-export/1", "exported_at": utcnow(),
        "patient": _row(patient), "sessions": [_row(s) for s in sessions],
        "runs": [_row(r, ("finish_report",)) for r in runs],
        "models": [_row(m, ("weights",)) for m in models],
        "tuning_results": [_row(t) for t in tunings],
    }


def _recordings(db: Session, patient_id: int) -> list[tuple[Run, dict[str, store.FloatArray]]]:
    runs = db.scalars(select(Run).where(Run.patient_id == patient_id, Run.n_samples > 0)
                      .order_by(Run.id)).all()
    loaded = store.load_many(db, runs={r.id: list(r.columns or []) for r in runs})
    return [(r, loaded[r.id]) for r in runs]


def export_zip(db: Session, *, patient: Patient) -> bytes:
    """A zip of ``patient.json`` and one CSV per recorded run (``runs/run-<id>.csv``)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("patient.json", json.dumps(patient_record(db, patient=patient),
                                               default=str, indent=1))
        for run, cols in _recordings(db, patient.id):
            zf.writestr(f"runs/run-{run.id}.csv", to_csv(store.to_recording(cols)))
    return buf.getvalue()


def _sampled(values: store.FloatArray, period_ms: float, unit: str) -> dict[str, Any]:
    return {"origin": {"value": 0, "unit": unit, "system": "http://unitsofmeasure.org",
                       "code": unit},
            "period": period_ms, "dimensions": 1,
            "data": " ".join(f"{v:.4f}".rstrip("0").rstrip(".") for v in values)}


def _observation(run: Run, cols: dict[str, store.FloatArray], patient_ref: str,
                 device_ref: str | None) -> dict[str, Any]:
    period_ms = float(run.ts_s or np.median(np.diff(cols["t_s"]))) * 1000.0
    components = [
        ("knee angle relative to rest", cols["angle_deg"], "deg"),
        ("reference angle", cols["ref_deg"], "deg"),
        ("delivered pulse width", cols["pw_us"], "us"),
    ]
    obs: dict[str, Any] = {
        "resourceType": "Observation", "id": f"run-{run.id}", "status": "final",
        "code": {"text": f"NMES {run.kind} run"
                 + (f" ({run.reference}, {run.gains_source} gains)" if run.reference else "")},
        "subject": {"reference": patient_ref},
        "effectiveDateTime": (run.started_at or run.created_at).isoformat(),
        "component": [{"code": {"text": name}, "valueSampledData": _sampled(v, period_ms, unit)}
                      for name, v, unit in components],
    }
    if device_ref:
        obs["device"] = {"reference": device_ref}
    return obs


def export_fhir(db: Session, *, patient: Patient) -> dict[str, Any]:
    """A FHIR R4 (R4B) collection Bundle: Patient, Devices, one Observation per recording.

    Built and validated with ``fhir.resources``; samples are SampledData at the run's period.
    """
    from fhir.resources.R4B.bundle import Bundle

    patient_ref = f"Patient/{patient.id}"
    resources: list[dict[str, Any]] = [{
        "resourceType": "Patient", "id": str(patient.id),
        "identifier": [{"system": "urn:nmes:patient-code", "value": patient.code}],
        **({"gender": {"female": "female", "male": "male", "other": "other"}[patient.sex]}
           if patient.sex else {}),
        **({"birthDate": str(patient.birth_year)} if patient.birth_year else {}),
    }]
    recordings = _recordings(db, patient.id)
    device_ids = sorted({r.device_id for r, _ in recordings if r.device_id})
    for dev in db.scalars(select(Device).where(Device.id.in_(device_ids))):
        resources.append({"resourceType": "Device", "id": f"device-{dev.id}",
                          "deviceName": [{"name": dev.name, "type": "user-friendly-name"}]})
    for run, cols in recordings:
        resources.append(_observation(run, cols, patient_ref,
                                      f"Device/device-{run.device_id}" if run.device_id else None))
    bundle = Bundle.model_validate({
        "resourceType": "Bundle", "type": "collection", "timestamp": utcnow().isoformat(),
        "entry": [{"fullUrl": f"urn:nmes:{res['resourceType']}/{res['id']}", "resource": res}
                  for res in resources],
    })
    out: dict[str, Any] = json.loads(bundle.model_dump_json(exclude_none=True))
    out.setdefault("meta", {})["tag"] = [{"code": f"fhir-{FHIR_VERSION}"}]
    return out
