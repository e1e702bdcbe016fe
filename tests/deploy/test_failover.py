"""Losing an API process costs no run: ``nmes serve --workers 2`` in production mode
(PostgreSQL + Redis), real ``nmes bridge`` processes on simulated knees with the default 3 s
link rule, one API process SIGKILLed mid-run. The listening socket stays with the live process
(and the supervisor that restarts the dead one), so a bridge whose connection was reset
reconnects to the same URL at once (``bridge.client.LINK_RETRIES``) and no bridge goes 3 s
without an answer: every run completes with all its samples.

The load is modest (a shared 2-core machine): ``nmes bench api --devices N --kill-api-at-s T``
is the check with more chairs.
"""

from __future__ import annotations

import os
import random
import signal
import time
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select, text

from backend.db import make_engine, make_sessionmaker
from backend.models import Run, RunChunk
from backend.services import accounts, patients, runs, sessions
from backend.states import RUN_ACTIVE
from bridge.safety import MAX_PW_HOLD_LIMIT_S
from nmes import paper
from nmes_cli.bench_devices import api_processes
from tests.support import free_port
from tests.support.processes import Processes, base_env, nmes

pytestmark = [pytest.mark.postgres, pytest.mark.slow]

CHAIRS = 4
RUN_S = 20.0
TS_S = 0.005
SECRET = "a-real-secret-for-the-failover-test-0123456789"


def _seed(url: str, n: int) -> list[tuple[int, str]]:
    """A clinic with ``n`` chairs, each with a patient at the controlled-runs step and one
    confirmed run of :data:`RUN_S`; (run id, device token) per chair."""
    engine = make_engine(url)
    out = []
    with make_sessionmaker(engine)() as db:
        # run ids far from the other tiers' (Redis pub/sub channels are not per database)
        db.execute(text(f"ALTER SEQUENCE runs_id_seq RESTART WITH "
                        f"{random.randrange(10**6, 10**9)}"))
        seed = accounts.seed_clinic(db, clinic_name="Failover clinic", admin_username="admin",
                                    admin_password="admin password 1", clinician_username="clin",
                                    clinician_password="clin password 1")
        for i in range(n):
            device, token = accounts.create_device(db, name=f"chair {i}",
                                                   clinic_id=seed.clinic.id)
            patient = patients.create_patient(db, clinic_id=seed.clinic.id,
                                              fields={"code": f"F{i}", "condition": "healthy"})
            s = sessions.create_session(db, patient=patient, clinician_id=seed.clinician.id)
            sessions.setup(db, session=s, frequency_hz=25, current_ma=80,
                           electrode="50x90 mm", resting_angle_deg=0.0, device_id=device.id)
            s.state, s.rho_min_us, s.rho_max_us, s.pw_upper_us = (
                "controlled", 120.0, 240.0, 250.0)
            run = runs.plan_run(db, session=s, kind="controlled",
                                created_by_id=seed.clinician.id,
                                params={"reference": "sine", "gains_source": "empirical",
                                        "gains": paper.gains_dict(paper.empirical_gains(1)),
                                        "duration_s": RUN_S})
            runs.confirm_run(db, run=run, user_id=seed.clinician.id)
            out.append((run.id, token))
        db.commit()
    engine.dispose()
    return out


def _runs(url: str, ids: list[int]) -> dict[int, dict[str, Any]]:
    engine = make_engine(url)
    with make_sessionmaker(engine)() as db:
        rows = {r.id: {"status": r.status, "stop_cause": r.stop_cause,
                       "reported": (r.finish_report or {}).get("n_samples")}
                for r in db.scalars(select(Run).where(Run.id.in_(ids)))}
        for run_id, n in db.execute(select(RunChunk.run_id, func.sum(RunChunk.n_samples))
                                    .where(RunChunk.run_id.in_(ids))
                                    .group_by(RunChunk.run_id)):
            rows[run_id]["samples"] = int(n)
    engine.dispose()
    return rows


def test_a_killed_api_process_stops_no_run(processes: Processes, pg_url: str, redis_url: str,
                                           tmp_path: Path) -> None:
    env = base_env(DATABASE_URL=pg_url, REDIS_URL=redis_url, NMES_ENV="production",
                   SECRET_KEY=SECRET, NMES_QUEUE=f"nmes-failover-{random.randrange(10**9)}",
                   NMES_DATA_DIR=str(tmp_path / "data"))
    migrate = processes.start("migrate", nmes("migrate"), env)
    assert migrate.wait(timeout=120) == 0, processes.log("migrate")
    chairs = _seed(pg_url, CHAIRS)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    api = processes.start("api", nmes("serve", "--no-migrate", "--no-worker", "--workers", "2",
                                      "--port", str(port)), env)
    processes.wait_http("api", url + "/readyz")
    deadline = time.monotonic() + 60
    while len(api_processes(api.pid)) < 2:
        assert time.monotonic() < deadline, processes.logs()
        time.sleep(0.2)
    for i, (_, token) in enumerate(chairs):
        processes.start(f"bridge{i}", nmes(
            "bridge", "--backend", url, "--simulated", "healthy", "--seed", str(i),
            "--journal", str(tmp_path / f"journal{i}.sqlite3"),
            # the link rule at its default (3 s) is what this test is about; the hold rule at
            # its largest limit, so a host's freeze of this crowded VM is not what stops a run
            "--max-pw-hold-ms", str(round(MAX_PW_HOLD_LIMIT_S * 1000))),
            {**env, "NMES_DEVICE_TOKEN": token})
    ids = [run_id for run_id, _ in chairs]
    deadline = time.monotonic() + 120
    while any(r["status"] != "running" or r.get("samples", 0) < 400
              for r in _runs(pg_url, ids).values()):  # every run 2 s in
        assert time.monotonic() < deadline, (_runs(pg_url, ids), processes.logs())
        time.sleep(0.2)
    victim = api_processes(api.pid)[0]
    os.kill(victim, signal.SIGKILL)
    deadline = time.monotonic() + RUN_S + 120
    while True:
        final = _runs(pg_url, ids)
        if not any(r["status"] in RUN_ACTIVE for r in final.values()):
            break
        assert time.monotonic() < deadline, (final, processes.logs())
        time.sleep(0.5)
    assert processes.alive("api"), processes.logs()  # the supervisor lives on
    assert all(r["status"] == "completed" and r["stop_cause"] is None
               for r in final.values()), (final, processes.logs())
    # no sample lost: the server holds every sample the bridge recorded (a tick the crowded
    # machine made the loop miss is skipped by the bridge, reported, not lost)
    assert all(r["samples"] == r["reported"] for r in final.values()), final
    assert all(r["samples"] >= 0.98 * round(RUN_S / TS_S) for r in final.values()), final
    retried = sum("retrying at once" in processes.log(f"bridge{i}") for i in range(CHAIRS))
    print(f"\n{CHAIRS} chairs, API process {victim} killed: {retried} bridges reconnected "
          f"at once; runs {[r['status'] for r in final.values()]}")
