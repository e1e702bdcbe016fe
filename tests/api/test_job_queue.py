"""Queueing a job from the API process: a thin Celery client, after the commit, nothing heavy.

The API sends ``nmes.run_job`` by name on the broker of its settings; it must load neither
torch (training) nor the workers' Celery app (``workers.app``) to do so. The check runs in a
fresh interpreter, so that what other tests imported does not hide an import.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.support import REPO_ROOT

SCRIPT = textwrap.dedent('''
    import json, sys
    from pathlib import Path

    from backend import job_queue
    from backend.app import create_app
    from backend.db import make_engine, make_sessionmaker
    from backend.services import jobs
    from backend.settings import Settings
    from nmes.plant import VirtualKnee
    from nmes.protocols import IdentificationRun, execute
    from nmes.recordings import to_csv
    from nmes_cli.serve_cmd import migrate
    from tests.integration import seeding
    from backend.services import exchange

    data = Path(sys.argv[1])
    settings = Settings(DATABASE_URL=f"sqlite:///{data / 'db.sqlite3'}", NMES_DATA_DIR=data,
                        REDIS_URL=None, CELERY_BROKER_URL=None)
    migrate(settings.database_url)
    create_app(settings)  # configures the queue of this process from the settings
    factory = make_sessionmaker(make_engine(settings.database_url))
    knee = VirtualKnee.from_preset("healthy", 1)
    rec = execute(IdentificationRun(180.0, 260.0, "healthy", 1, duration_s=8.0), knee)
    with factory() as db:
        clinic = seeding.seed_clinic(db)
        patient = seeding.new_patient(db, clinic, "Q1")
        exchange.import_recording(db, patient=patient, csv_text=to_csv(rec), name="id.csv",
                                  role="identification", reference=None, session_id=None,
                                  created_by_id=clinic.clinician_id)
        job = jobs.enqueue(db, kind="train_model", patient=patient, requested_by_id=None)
        before_commit = sorted(p.name for p in (data / "broker" / "queue").glob("*"))
        db.commit()
    sent = sorted(p.name for p in (data / "broker" / "queue").glob("*"))
    print(json.dumps({"job": job.id, "before_commit": before_commit, "sent": sent,
                      "client": type(job_queue.current()).__name__,
                      "torch": "torch" in sys.modules,
                      "worker_app": "workers.app" in sys.modules,
                      "workers": sorted(m for m in sys.modules if m.startswith("workers"))}))
''')


@pytest.mark.slow  # a fresh interpreter importing the API
def test_queueing_a_job_loads_neither_torch_nor_the_worker_app(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=240, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["client"] == "CeleryQueue"
    assert report["before_commit"] == [] and len(report["sent"]) == 1  # sent after the commit
    assert not report["torch"], "queueing a job imported torch"
    assert not report["worker_app"] and report["workers"] == [], report["workers"]
