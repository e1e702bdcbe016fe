"""Worker settings from the environment and the Celery configuration built from them.

With nothing configured the embedded default applies: Celery's ``filesystem://`` broker in
folders under the data dir (``NMES_DATA_DIR``, default ``var``) and the SQLite database of the
app. ``CELERY_BROKER_URL`` (Redis or RabbitMQ) or ``REDIS_URL`` select a real broker, and
``DATABASE_URL`` PostgreSQL: then any number of worker processes on any machines. Results live
in the job rows, so Celery's result backend is off unless ``CELERY_RESULT_BACKEND`` is set.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field, model_validator

from backend.settings import Settings


class WorkerSettings(Settings):
    """The backend's settings plus what the workers need.

    Environment names (besides the backend's, the broker and ``NMES_QUEUE`` among them):
    ``CELERY_RESULT_BACKEND``, ``NMES_JOB_LEASE_S``, ``NMES_SWEEP_INTERVAL_S``,
    ``NMES_REQUEUE_AFTER_S``, ``NMES_JOB_TIME_LIMIT_S``, ``NMES_JOB_MAX_ATTEMPTS``,
    ``NMES_TASK_MAX_RETRIES``, ``NMES_PROGRESS_INTERVAL_S``.
    """

    celery_result_backend: str | None = Field(default=None, alias="CELERY_RESULT_BACKEND")
    job_lease_s: float = Field(default=10.0, gt=0, alias="NMES_JOB_LEASE_S")
    """A running job whose heartbeat is older than this is taken to have lost its worker. The
    attempt's heartbeat renews it every quarter lease (2.5 s), so a live worker misses three
    beats before it loses its job; a killed worker's job is taken over within a lease and a
    sweep (<= 12 s with the defaults, docs/workers.md)."""
    sweep_interval_s: float = Field(default=2.0, gt=0, alias="NMES_SWEEP_INTERVAL_S")
    """How often each worker looks for jobs whose worker died (and lost messages): one
    indexed query of the running jobs, cheap enough to run this often."""
    requeue_after_s: float = Field(default=900.0, gt=0, alias="NMES_REQUEUE_AFTER_S")
    """A queued job untouched this long is sent again (its message may have been lost)."""
    job_time_limit_s: float = Field(default=3600.0, gt=0, alias="NMES_JOB_TIME_LIMIT_S")
    max_attempts: int = Field(default=3, ge=1, alias="NMES_JOB_MAX_ATTEMPTS")
    """Attempts of one job (worker deaths included) before it is marked failed."""
    task_max_retries: int = Field(default=3, ge=0, alias="NMES_TASK_MAX_RETRIES")
    """Celery retries of a task after a transient database or broker error."""
    progress_interval_s: float = Field(default=0.5, gt=0, alias="NMES_PROGRESS_INTERVAL_S")
    """Progress is written to the job row at most this often (and the cancel flag read)."""

    @model_validator(mode="after")
    def _check_lease(self) -> WorkerSettings:
        # the heartbeat thread wakes every progress interval and renews the lease when a
        # quarter of it has passed: it cannot renew more often than it wakes
        if self.progress_interval_s * 4 > self.job_lease_s:
            raise ValueError(
                f"NMES_PROGRESS_INTERVAL_S={self.progress_interval_s:g} is too long for "
                f"NMES_JOB_LEASE_S={self.job_lease_s:g}: the heartbeat must be able to renew "
                "the lease at least 4 times per lease (use at most a quarter of the lease)")
        return self

    @property
    def visibility_timeout_s(self) -> float:
        """Redis redelivers an unacknowledged message after this long: beyond the hard limit,
        so a live worker's task is never delivered a second time."""
        return self.job_time_limit_s + 600.0


def celery_config(settings: WorkerSettings) -> dict[str, Any]:
    """Celery settings: late acknowledgement, one message per process, the job row as result."""
    conf: dict[str, Any] = {
        "broker_url": settings.broker_url,
        "result_backend": settings.celery_result_backend,
        "task_ignore_result": settings.celery_result_backend is None,
        "task_default_queue": settings.queue,
        "task_acks_late": True,
        # a task whose process died is redelivered; the job row bounds the attempts
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        "task_serializer": "json",
        "accept_content": ["json"],
        "task_soft_time_limit": settings.job_time_limit_s,
        "task_time_limit": settings.job_time_limit_s + 60.0,
        "broker_connection_retry_on_startup": True,
        "worker_hijack_root_logger": False,
        "worker_send_task_events": False,
        "enable_utc": True,
    }
    if settings.embedded_broker:
        conf["broker_transport_options"] = settings.filesystem_transport_options()
        # broadcast control needs a fanout exchange the file transport emulates poorly
        conf["worker_enable_remote_control"] = False
    elif settings.broker_url.startswith(("redis://", "rediss://", "unix://")):
        conf["broker_transport_options"] = {
            "visibility_timeout": settings.visibility_timeout_s}
    return conf
