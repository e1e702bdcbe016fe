"""``nmes bench ui-history``: server time of a patient's history page with five sessions.

A temp SQLite database holds one patient with five closed sessions, each with an
identification-like run and four controlled runs (sine/step x empirical/tuned, 30 s at 200 Hz,
with metrics), tuning results and a model version per session. The page is requested through
the ASGI app in process (no network); the figure is the median over ``--repeats``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

N_SESSIONS = 5


def _seed(app: Any) -> tuple[int, int]:
    import numpy as np

    from backend.models import Run, RunChunk, TherapySession, TuningRecord, utcnow
    from backend.services import accounts, modeling, patients
    from backend.services import recording_store as store
    from nmes.metrics import run_metrics

    with app.state.sessionmaker() as db:
        clinic = accounts.create_clinic(db, name="Bench clinic")
        admin = accounts.create_user(db, username="bench-admin", password="bench-password",
                                     role="platform_admin", clinic_id=clinic.id)
        patient = patients.create_patient(db, clinic_id=clinic.id,
                                          fields={"code": "B1", "condition": "sci"})
        rng = np.random.default_rng(0)
        t = np.arange(6000) * 0.005
        for number in range(1, N_SESSIONS + 1):
            s = TherapySession(patient_id=patient.id, number=number, state="closed",
                               session_date=utcnow().date(), closed_at=utcnow(),
                               rho_min_us=190, rho_max_us=330, pw_upper_us=330)
            db.add(s)
            db.flush()
            for ref in ("sine", "step"):
                ref_deg = 25 - 15 * np.cos(2 * np.pi * t / 10) if ref == "sine" \
                    else np.full_like(t, 30.0)
                for src in ("empirical", "tuned"):
                    angle = ref_deg + rng.normal(0, 3, t.size)
                    cols = {"t_s": t, "ref_deg": ref_deg, "angle_deg": angle,
                            "pw_us": rng.uniform(190, 330, t.size)}
                    run = Run(patient_id=patient.id, session_id=s.id, kind="controlled",
                              role=src, reference=ref, gains_source=src, alpha1=1, alpha2=2,
                              ks=30, beta=5, pw_upper_us=330, duration_s=30, ts_s=0.005,
                              status="completed", n_chunks=2, n_samples=t.size,
                              columns=list(cols), finished_at=utcnow(),
                              metrics=run_metrics(ref, t, ref_deg, angle).to_dict())
                    db.add(run)
                    db.flush()
                    for seq, part in enumerate((slice(0, 3000), slice(3000, None))):
                        packed = store.pack(store.validate_columns(
                            {c: v[part] for c, v in cols.items()}, pw_upper_us=330))
                        db.add(RunChunk(run_id=run.id, seq=seq, n_samples=packed.n_samples,
                                        t0_s=packed.t0_s, t1_s=packed.t1_s, data=packed.data,
                                        digest=packed.digest))
                cands = [{"gains": {"alpha1": 1 + k, "alpha2": 2, "ks": 30, "beta": 3},
                          "cost": 5.0 + k, "response": {"t_s": t[::4].tolist(),
                                                        "angle_deg": ref_deg[::4].tolist()}}
                         for k in range(6)]
                db.add(TuningRecord(patient_id=patient.id, session_id=s.id, reference=ref,
                                    candidates=cands, chosen_index=0,
                                    chosen_gains=cands[0]["gains"]))
            modeling.create_model_version(db, patient_id=patient.id, weights=b"w" * 1000,
                                          run_ids=[], metrics={"corr_pw_angle": 0.8})
        db.commit()
        return patient.id, admin.id


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Median server time of GET /patients/{id}/history (five sessions, 20 runs)."""
    from alembic import command
    from alembic.config import Config
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.auth import CSRF_COOKIE, SESSION_COOKIE
    from backend.models import User
    from backend.services import accounts
    from backend.settings import Settings

    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.sqlite3'}"
        cfg = Config(str(root / "alembic.ini"))
        cfg.set_main_option("script_location", str(root / "migrations"))
        cfg.set_main_option("sqlalchemy.url", url)
        command.upgrade(cfg, "head")
        app = create_app(Settings(DATABASE_URL=url, SECRET_KEY="bench", REDIS_URL=None,
                                  CELERY_BROKER_URL=None))
        patient_id, admin_id = _seed(app)
        with app.state.sessionmaker() as db:
            user = db.get(User, admin_id)
            assert user is not None
            login = accounts.open_session(db, user=user, ip="bench", max_age_s=3600)
            db.commit()
        client = TestClient(app)
        client.cookies.set(SESSION_COOKIE, login.session_token)
        client.cookies.set(CSRF_COOKIE, login.csrf_token)
        times, size = [], 0
        for _ in range(max(1, args.repeats) + 1):
            t0 = time.perf_counter()
            r = client.get(f"/patients/{patient_id}/history")
            times.append(time.perf_counter() - t0)
            r.raise_for_status()
            size = len(r.content)
        app.state.engine.dispose()
    times = times[1:]  # the first request warms the template cache
    return {"history_page_median_ms": round(1000 * statistics.median(times), 1),
            "history_page_max_ms": round(1000 * max(times), 1), "sessions": N_SESSIONS,
            "runs": 4 * N_SESSIONS, "html_bytes": size, "repeats": len(times)}
