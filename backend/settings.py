"""Backend settings from the environment (pydantic-settings); never read at import time."""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from nmes.paper import REST_BETWEEN_RUNS_S

DEFAULT_SECRET_KEY = "dev-insecure-secret-key-change-me"
FILESYSTEM_BROKER = "filesystem://"
MIN_SECRET_KEY_BYTES = 32
KNOWN_DEFAULT_KEYS = frozenset({
    DEFAULT_SECRET_KEY, "changeme", "change-me", "change_me", "secret", "secret-key",
    "secret_key", "changeit", "please-change-me", "your-secret-key", "insecure", "default",
    "development", "test-secret", "0" * 32, "0" * 64,
})
"""Keys that a production installation refuses although they may be long enough: the project's
own development default and placeholders of tutorials and compose files."""

POLL_READ_SLOTS = 4
"""Database reads that the waiting long polls of one API process make at once."""
REQUEST_LINE_PER_SLOT = 5
"""The default line of requests waiting for a slot, per slot. The wait in line is bounded in
time (``NMES_REQUEST_QUEUE_S``) anyway; a line only as long as the slots shed the bursts of
100 chairs' uploads (2 a second each) that the slots would have served within the wait."""
POOL_RESERVE = POLL_READ_SLOTS + 2
"""Connections a process needs beside its admitted requests': the waiting long polls' reads,
the run sweeper and a refusal's audit entry (written in a transaction of its own)."""

IpNetwork = ipaddress.IPv4Network | ipaddress.IPv6Network


def secret_key_problem(key: str) -> str | None:
    """Why ``key`` is not acceptable as a production SECRET_KEY, or None if it is."""
    if key.strip().lower() in KNOWN_DEFAULT_KEYS or "change-me" in key.lower():
        return "refuses the default SECRET_KEY (a known placeholder): set a random SECRET_KEY"
    if len(key.encode("utf-8")) < MIN_SECRET_KEY_BYTES:
        return (f"refuses a SECRET_KEY shorter than {MIN_SECRET_KEY_BYTES} bytes "
                f"(got {len(key.encode('utf-8'))}): use e.g. `openssl rand -hex 32`")
    return None


def _networks(value: object) -> list[IpNetwork]:
    if value is None or value == "":
        return []
    items = value.split(",") if isinstance(value, str) else list(value)  # type: ignore[call-overload]
    return [ipaddress.ip_network(str(item).strip(), strict=False) for item in items
            if str(item).strip()]


class Settings(BaseSettings):
    """Configuration of one API process.

    Environment names: ``DATABASE_URL``, ``REDIS_URL``, ``CELERY_BROKER_URL``, ``SECRET_KEY``,
    ``AUDIT_KEY``, ``NMES_ENV``, ``NMES_DATA_DIR``, ``NMES_TRUSTED_PROXIES``,
    ``NMES_AUDIT_ANCHOR``, ``NMES_AUDIT_CHECKPOINT_S``, ``NMES_API_DOCS``,
    ``NMES_DEVICE_LEASE_S``, ``NMES_STOP_GRACE_S``, ``NMES_RUN_SWEEP_S``, ``NMES_METRICS_TOKEN``,
    ``NMES_REST_BETWEEN_RUNS_S``,
    ``NMES_MAX_REQUESTS``, ``NMES_REQUEST_QUEUE_S``, ``NMES_DB_POOL_SIZE``,
    ``NMES_DB_MAX_OVERFLOW``, ``NMES_DB_POOL_TIMEOUT_S``, ``NMES_QUEUE``,
    ``NMES_TRAINING_CONFIG``. The broker, the queue and the training configuration are what
    the API needs to queue a job; the workers' settings extend these
    (``workers.config.WorkerSettings``).
    """

    model_config = SettingsConfigDict(env_prefix="", extra="ignore", populate_by_name=True)

    database_url: str = Field(default="", alias="DATABASE_URL")
    redis_url: str | None = Field(default=None, alias="REDIS_URL")
    celery_broker_url: str | None = Field(default=None, alias="CELERY_BROKER_URL")
    secret_key: str = Field(default=DEFAULT_SECRET_KEY, alias="SECRET_KEY")
    audit_key: str | None = Field(default=None, alias="AUDIT_KEY")
    """Key of the audit chain's HMAC; default: derived from SECRET_KEY (never stored)."""
    env: Literal["development", "production"] = Field(default="development", alias="NMES_ENV")
    data_dir: Path = Field(default=Path("var"), alias="NMES_DATA_DIR")
    trusted_proxies: Annotated[list[IpNetwork], NoDecode] = Field(
        default_factory=list, alias="NMES_TRUSTED_PROXIES")
    """Addresses (or networks, comma-separated) of the reverse proxies whose
    ``X-Forwarded-For`` is believed; from anyone else the header is ignored."""
    audit_anchor_path: Path | None = Field(default=None, alias="NMES_AUDIT_ANCHOR")
    """Append-only file of the audit chain's signed checkpoints (default under the data dir)."""
    audit_checkpoint_s: float = Field(default=30.0, ge=0, alias="NMES_AUDIT_CHECKPOINT_S")
    """A process writes a checkpoint after a commit at most this often (0: after every one)."""
    api_docs: bool | None = Field(default=None, alias="NMES_API_DOCS")
    """Serve /docs (Swagger UI); ``None`` = in development only."""
    metrics_token: str | None = Field(default=None, alias="NMES_METRICS_TOKEN")
    """Bearer token of the Prometheus scraper on /metrics (else admins only)."""
    device_lease_s: float = Field(default=60.0, gt=0, alias="NMES_DEVICE_LEASE_S")
    """A run whose device said nothing about it for this long is stopped (``device_lost``)."""
    stop_grace_s: float = Field(default=5.0, gt=0, alias="NMES_STOP_GRACE_S")
    """A stop the bridge has not answered with its finish report within this ends the run."""
    run_sweep_s: float = Field(default=1.0, ge=0, alias="NMES_RUN_SWEEP_S")
    rest_between_runs_s: float = Field(default=REST_BETWEEN_RUNS_S, ge=0, le=3600,
                                       alias="NMES_REST_BETWEEN_RUNS_S")
    """The rest between runs a new clinic starts with (an admin sets each clinic's own)."""
    """Period of the run sweeper of each API process (0: none)."""
    max_requests: int = Field(default=10, ge=1, le=500, alias="NMES_MAX_REQUESTS")
    """Requests one API process handles at once (long polls only until they start to wait);
    beyond, a request waits in line up to ``request_queue_s``, then gets 503 + Retry-After."""
    request_queue_s: float = Field(default=1.0, ge=0, le=30, alias="NMES_REQUEST_QUEUE_S")
    """The longest wait in line for a request slot (s); 0: shed at once."""
    request_line: int = Field(default=0, ge=0, le=5000, alias="NMES_REQUEST_LINE")
    """The longest line of requests waiting for a slot; 0 (default): ``REQUEST_LINE_PER_SLOT``
    times ``max_requests``. Beyond it a request is shed at once."""
    db_pool_size: int = Field(default=0, ge=0, alias="NMES_DB_POOL_SIZE")
    """Database connections kept by one API process; 0 (default): ``max_requests`` +
    :data:`POOL_RESERVE`, the fewest with which no admitted request waits for one."""
    db_max_overflow: int = Field(default=4, ge=0, alias="NMES_DB_MAX_OVERFLOW")
    """Connections opened beyond the pool in a burst (closed again when returned)."""
    db_pool_timeout_s: float = Field(default=5.0, gt=0, alias="NMES_DB_POOL_TIMEOUT_S")
    """The longest wait for a connection (s); then the request gets 503 + Retry-After."""
    session_max_age_s: int = 12 * 3600
    login_max_failures: int = 5
    """Failed logins of one username from one address per window (then 429 for that pair)."""
    login_max_failures_per_user: int = 50
    """Failed logins of one username from all addresses per window (the ceiling)."""
    login_max_failures_per_address: int = 20
    """Failed logins from one address over all usernames per window (password spraying)."""
    login_window_s: int = 15 * 60
    cookie_secure: bool | None = None
    """Secure flag of the cookies; ``None`` = on in production only."""
    queue: str = Field(default="nmes", alias="NMES_QUEUE")
    """The broker queue jobs are sent to and the workers consume."""
    training_config: str = Field(default="default", alias="NMES_TRAINING_CONFIG")
    """Identification configuration of new jobs: a name in ``nmes.identification.CONFIGS``
    or a JSON object of :class:`~nmes.identification.IdentificationConfig` fields."""

    @model_validator(mode="before")
    @classmethod
    def _parse_networks(cls, data: object) -> object:
        if isinstance(data, dict):
            for key in ("NMES_TRUSTED_PROXIES", "trusted_proxies"):
                if key in data:
                    data = {**data, key: _networks(data[key])}
        return data

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.env == "production":
            problem = secret_key_problem(self.secret_key)
            if problem:
                raise ValueError(f"NMES_ENV=production {problem}")
            if self.audit_key is not None and secret_key_problem(self.audit_key):
                raise ValueError(f"NMES_ENV=production: AUDIT_KEY "
                                 f"{secret_key_problem(self.audit_key)}")
        if self.request_line == 0:
            self.request_line = REQUEST_LINE_PER_SLOT * self.max_requests
        if self.db_pool_size == 0:
            self.db_pool_size = self.max_requests + POOL_RESERVE
        elif self.db_pool_size < self.max_requests + POOL_RESERVE:
            raise ValueError(
                f"NMES_DB_POOL_SIZE={self.db_pool_size} is too small for NMES_MAX_REQUESTS="
                f"{self.max_requests}: admitted requests would wait for a connection; use at "
                f"least {self.max_requests + POOL_RESERVE} (the requests + {POOL_RESERVE} for "
                "the long polls' reads, the sweeper and refusals' audit entries) or 0")
        if not self.database_url:
            self.database_url = f"sqlite:///{(self.data_dir / 'nmes.sqlite3').as_posix()}"
        if self.audit_anchor_path is None:
            self.audit_anchor_path = self.data_dir / "audit-anchor.jsonl"
        return self

    @property
    def secure_cookies(self) -> bool:
        """Whether cookies carry the Secure flag."""
        return self.env == "production" if self.cookie_secure is None else self.cookie_secure

    @property
    def serve_api_docs(self) -> bool:
        """Whether /docs is served (off in production unless NMES_API_DOCS=1)."""
        return self.env == "development" if self.api_docs is None else self.api_docs

    @property
    def audit_hmac_key(self) -> bytes:
        """The key of the audit chain: AUDIT_KEY, else one derived from SECRET_KEY."""
        if self.audit_key:
            return self.audit_key.encode("utf-8")
        return hmac.new(self.secret_key.encode("utf-8"), b"nmes audit chain v1",
                        hashlib.sha256).digest()

    @property
    def broker_url(self) -> str:
        """``CELERY_BROKER_URL``, else ``REDIS_URL``, else the filesystem broker."""
        return self.celery_broker_url or self.redis_url or FILESYSTEM_BROKER

    @property
    def embedded_broker(self) -> bool:
        """Whether the embedded filesystem broker (folders under the data dir) is used."""
        return self.broker_url.startswith(FILESYSTEM_BROKER.rstrip("/"))

    @property
    def broker_dir(self) -> Path:
        """Folder of the filesystem broker's message files."""
        return self.data_dir / "broker"

    def filesystem_transport_options(self) -> dict[str, Any]:
        """Celery's options of the filesystem broker (its folders are created)."""
        folders = {name: self.broker_dir / name for name in ("queue", "processed", "control")}
        for folder in folders.values():
            folder.mkdir(parents=True, exist_ok=True)
        return {"data_folder_in": str(folders["queue"]), "data_folder_out": str(folders["queue"]),
                "processed_folder": str(folders["processed"]), "store_processed": False,
                "control_folder": str(folders["control"]), "polling_interval": 0.5}

    def identification_config(self) -> dict[str, Any]:
        """The identification configuration of new jobs, as a dict of its fields."""
        from nmes.identification.config import IdentificationConfig, resolve_config

        text = self.training_config.strip()
        if text.startswith("{"):
            try:
                return IdentificationConfig.from_dict(json.loads(text)).to_dict()
            except (json.JSONDecodeError, TypeError, ValueError) as exc:
                raise ValueError(f"NMES_TRAINING_CONFIG is not a valid configuration: {exc}"
                                 ) from None
        return resolve_config(text).to_dict()
