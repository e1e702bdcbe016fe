"""Structured logs (one JSON object a line) that carry no patient data.

What reaches a log line is scrubbed in one place, :class:`PatientDataFilter`, attached to the
handler, so it holds for every logger (uvicorn, SQLAlchemy, Celery, ours) and for both formats:

- query strings are cut from request paths (a patient search ``?q=`` would name a patient);
  paths themselves carry numeric ids only;
- ``extra`` fields named like patient attributes, recordings or credentials are replaced by
  ``[redacted]`` (:data:`REDACTED_FIELDS`);
- the values a database error quotes are removed: SQLAlchemy's ``[parameters: ...]`` and
  PostgreSQL's ``Key (code)=(H1)`` details, in messages and in tracebacks.

Patients are referred to by their numeric id only, never by code or name. Configuration by
environment: ``NMES_LOG_FORMAT`` (``json`` or ``text``; default json in production, text in
development) and ``NMES_LOG_LEVEL`` (default ``INFO``).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import logging.config
import os
import re
from typing import Any

LOG_FORMAT_ENV = "NMES_LOG_FORMAT"
LOG_LEVEL_ENV = "NMES_LOG_LEVEL"
ENV_NAMES = (LOG_FORMAT_ENV, LOG_LEVEL_ENV)
"""Environment variables read by this module."""
FORMATS = ("json", "text")
REDACTED = "[redacted]"
REDACTED_FIELDS = frozenset({
    # patient attributes (backend.models.Patient)
    "code", "patient_code", "full_name", "birth_year", "sex", "injury_level", "injury_date",
    "ais_grade", "notes",
    # recordings
    "samples", "t_s", "ref_deg", "angle_deg", "pw_us", "u_us", "columns_data",
    # credentials
    "password", "token", "device_token", "secret_key", "cookie", "csrf_token",
})
"""``extra`` keys whose values never reach a log line."""
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"

_SQL_PARAMETERS = re.compile(r"\[parameters: [^\n]*\]")
_PG_KEY_DETAIL = re.compile(r"(Key \([^)]*\)=\()[^\n]*?(\) )")
_QUERY = re.compile(r"(/[^\s?\"']*)\?[^\s\"']*")
# attributes every LogRecord has: anything else on a record came from ``extra``
_RECORD_ATTRS = frozenset(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {
    "message", "asctime", "color_message", "taskName"}


def scrub(text: str) -> str:
    """``text`` without the values a database error quotes and without URL query strings."""
    text = _SQL_PARAMETERS.sub("[parameters: [redacted]]", text)
    text = _PG_KEY_DETAIL.sub(r"\1[redacted]\2", text)
    return _QUERY.sub(r"\1?[redacted]", text)


def _strip_query(path: object) -> object:
    if isinstance(path, str) and "?" in path:
        return path.split("?", 1)[0]
    return path


class PatientDataFilter(logging.Filter):
    """Scrub every record in place (see the module notes); never drops a record."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.name == "uvicorn.access" and isinstance(record.args, tuple) \
                and len(record.args) == 5:
            client, method, path, version, status = record.args
            record.args = (client, method, _strip_query(path), version, status)
        try:
            message = record.getMessage()
        except (TypeError, ValueError):  # a malformed call: log its template only
            message = str(record.msg)
        record.msg, record.args = scrub(message), ()
        for key in list(vars(record)):
            if key in REDACTED_FIELDS:
                setattr(record, key, REDACTED)
        if record.exc_info and not record.exc_text:
            record.exc_text = logging.Formatter().formatException(record.exc_info)
        if record.exc_text:
            record.exc_text = scrub(record.exc_text)
        return True


def _json_value(value: Any) -> Any:
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, list | tuple):
        return [_json_value(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _json_value(v) for k, v in value.items()}
    return str(value)


class JsonFormatter(logging.Formatter):
    """One JSON object a line: ts, level, logger, message, pid, extras, exception."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": dt.datetime.fromtimestamp(record.created, dt.UTC).isoformat(
                timespec="milliseconds"),
            "level": record.levelname, "logger": record.name, "message": record.getMessage(),
            "pid": record.process,
        }
        for key, value in vars(record).items():
            if key not in _RECORD_ATTRS and not key.startswith("_"):
                out[key] = REDACTED if key in REDACTED_FIELDS else _json_value(value)
        if record.exc_info and not record.exc_text:
            record.exc_text = scrub(self.formatException(record.exc_info))
        if record.exc_text:
            out["exception"] = record.exc_text
        return json.dumps(out, ensure_ascii=False)


class TextFormatter(logging.Formatter):
    """The usual one-line text format; tracebacks scrubbed like the messages."""

    def formatException(self, ei: Any) -> str:  # noqa: N802  (logging's name)
        return scrub(super().formatException(ei))


def resolve_format(fmt: str | None = None) -> str:
    """``fmt``, else ``NMES_LOG_FORMAT``, else json in production and text otherwise."""
    chosen = fmt or os.environ.get(LOG_FORMAT_ENV) or (
        "json" if os.environ.get("NMES_ENV") == "production" else "text")
    if chosen not in FORMATS:
        raise ValueError(f"{LOG_FORMAT_ENV} must be one of {', '.join(FORMATS)}, got {chosen!r}")
    return chosen


def resolve_level(level: str | None = None) -> str:
    """``level``, else ``NMES_LOG_LEVEL``, else INFO (upper case, checked)."""
    chosen = (level or os.environ.get(LOG_LEVEL_ENV) or "INFO").upper()
    if chosen not in logging.getLevelNamesMapping():
        raise ValueError(f"{LOG_LEVEL_ENV}: unknown log level {chosen!r}")
    return chosen


def log_config(level: str | None = None, fmt: str | None = None) -> dict[str, Any]:
    """A :func:`logging.config.dictConfig` for the root, uvicorn and Celery loggers.

    Usable as uvicorn's ``log_config`` (each API process applies it) and by
    :func:`configure` in workers, the bridge and scripts.
    """
    lvl, chosen = resolve_level(level), resolve_format(fmt)
    handler = {"class": "logging.StreamHandler", "formatter": chosen,
               "filters": ["patient_data"], "stream": "ext://sys.stderr"}
    own = {"handlers": ["default"], "level": lvl, "propagate": False}
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "filters": {"patient_data": {"()": PatientDataFilter}},
        "formatters": {"json": {"()": JsonFormatter},
                       "text": {"()": TextFormatter, "fmt": TEXT_FORMAT}},
        "handlers": {"default": handler},
        "loggers": {"uvicorn": own, "uvicorn.access": dict(own), "uvicorn.error": {"level": lvl},
                    "celery": dict(own)},
        "root": {"handlers": ["default"], "level": lvl},
    }


def configure(level: str | None = None, fmt: str | None = None) -> None:
    """Apply :func:`log_config` to this process."""
    logging.config.dictConfig(log_config(level, fmt))
