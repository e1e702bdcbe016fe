"""The demo seed stores recordings the device's way (``runs.ingest_chunk``), not its own."""

from __future__ import annotations

import datetime as dt
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.models import Run, RunChunk
from backend.services import demo_seed, runs
from backend.services import recording_store as store
from nmes.recordings import Recording
from tests.api.world import World


def test_a_seeded_run_is_stored_chunk_by_chunk_through_the_device_path(
        world: World, db: Session, monkeypatch: pytest.MonkeyPatch) -> None:
    ingested: list[int] = []
    ingest = runs.ingest_chunk

    def counted(db: Session, *, run: Run, seq: int, columns: Any) -> Any:
        ingested.append(seq)
        return ingest(db, run=run, seq=seq, columns=columns)

    monkeypatch.setattr(runs, "ingest_chunk", counted)
    run = db.get(Run, world.ids["run"])
    assert run is not None
    n = store.MAX_CHUNK_SAMPLES + 150  # two chunks, the second short
    t = 0.02 * np.arange(n)
    rec = Recording(t, np.zeros(n), np.linspace(0.0, 12.0, n), np.full(n, 150.0), name="rho")
    run.duration_s = float(t[-1])
    clock = demo_seed._Clock(dt.date(2026, 1, 5))
    done = demo_seed._complete(db, run, rec, clinician_id=world.ids["clinician"], clock=clock,
                               rest_s=60.0)
    assert done.status == "completed" and done.n_chunks == 2 and done.n_samples == n
    assert ingested == [0, 1]
    chunks = db.scalars(select(RunChunk).where(RunChunk.run_id == run.id)
                        .order_by(RunChunk.seq)).all()
    assert [c.n_samples for c in chunks] == [store.MAX_CHUNK_SAMPLES, 150]
    back = store.load_many(db, runs={run.id: list(done.columns or [])})[run.id]
    np.testing.assert_allclose(back["angle_deg"], rec.angle_deg.astype(np.float32), rtol=1e-6)
    assert done.metrics  # computed from what was stored
