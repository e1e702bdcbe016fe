"""Prometheus metrics of the API (``GET /metrics``, prometheus-client exposition format).

Counted by each process: samples ingested, chunk upload latency, open long polls (by kind),
requests shed (503), missed deadlines the bridges report. Read from the database at scrape
time (the same on every process): runs by state, durations of finished jobs by kind. With
``PROMETHEUS_MULTIPROC_DIR`` set (several API processes) the per-process metrics are summed
over the processes by prometheus-client's multiprocess collector; without it a scrape sees
the process it reached.
"""

from __future__ import annotations

import os

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.models import Job, Run

SAMPLES_INGESTED = Counter("nmes_samples_ingested", "Samples stored from device chunks")
CHUNK_SECONDS = Histogram("nmes_chunk_upload_seconds", "Time to handle a chunk upload (PUT)",
                          buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0))
LONG_POLLS = Gauge("nmes_long_polls_open", "Device long polls open", ["kind"],
                   multiprocess_mode="livesum")
REQUESTS_SHED = Counter("nmes_requests_shed",
                        "Requests answered 503 + Retry-After because every request slot of "
                        "the process was in use (load shedding)")
MISSED_DEADLINES = Counter("nmes_bridge_missed_deadlines",
                           "Missed real-time deadlines reported by bridges in finish reports")


def _db_families(db: Session) -> list[GaugeMetricFamily]:
    runs = GaugeMetricFamily("nmes_runs", "Runs by state", labels=["state"])
    for status, n in db.execute(select(Run.status, func.count()).group_by(Run.status)):
        runs.add_metric([status], n)
    count = GaugeMetricFamily("nmes_job_duration_seconds_count", "Finished jobs, by kind",
                              labels=["kind", "state"])
    total = GaugeMetricFamily("nmes_job_duration_seconds_sum",
                              "Total run time of the finished jobs (s), by kind",
                              labels=["kind", "state"])
    rows = db.execute(select(Job.kind, Job.state, Job.started_at, Job.finished_at).where(
        Job.started_at.is_not(None), Job.finished_at.is_not(None)))
    sums: dict[tuple[str, str], list[float]] = {}
    for kind, state, started, finished in rows:
        if started is not None and finished is not None:
            sums.setdefault((kind, state), []).append((finished - started).total_seconds())
    for (kind, state), durations in sorted(sums.items()):
        count.add_metric([kind, state], len(durations))
        total.add_metric([kind, state], sum(durations))
    return [runs, count, total]


class _Families:
    def __init__(self, families: list[GaugeMetricFamily]) -> None:
        self.families = families

    def collect(self) -> list[GaugeMetricFamily]:
        return self.families


def exposition(db: Session) -> bytes:
    """The metrics page: this process's (or every process's) counters and the database's."""
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        from prometheus_client import multiprocess

        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry)
        own = generate_latest(registry)
    else:
        from prometheus_client import REGISTRY

        own = generate_latest(REGISTRY)
    from_db = CollectorRegistry(auto_describe=False)
    from_db.register(_Families(_db_families(db)))
    return own + generate_latest(from_db)
