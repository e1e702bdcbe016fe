"""Structured logs: one JSON object a line, and no patient data in any of them."""

from __future__ import annotations

import io
import json
import logging
import logging.config
import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy.exc import IntegrityError

from backend import logs
from backend.db import make_engine, make_sessionmaker
from backend.services import accounts, patients
from tests.support import free_port
from tests.support.processes import Processes, base_env, nmes

CODE = "ZQ7731"  # a patient code that must never reach a log


@pytest.fixture
def captured() -> Iterator[tuple[logging.Logger, io.StringIO]]:
    """A logger with the module's handler configuration writing JSON into a buffer."""
    config = logs.log_config("DEBUG", "json")
    handler_cfg = config["handlers"]["default"]
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logs.JsonFormatter())
    for name in handler_cfg["filters"]:
        assert config["filters"][name]["()"] is logs.PatientDataFilter
    handler.addFilter(logs.PatientDataFilter())
    logger = logging.getLogger(f"nmes.test.{id(stream)}")
    logger.setLevel(logging.DEBUG)
    logger.propagate = False
    logger.addHandler(handler)
    yield logger, stream
    logger.removeHandler(handler)


def _lines(stream: io.StringIO) -> list[dict[str, object]]:
    return [json.loads(line) for line in stream.getvalue().splitlines()]


def test_each_record_is_one_json_object_with_its_context(
        captured: tuple[logging.Logger, io.StringIO]) -> None:
    logger, stream = captured
    logger.info("job %s claimed", 12, extra={"job_id": 12, "patient_id": 3})
    logger.warning("two\nlines")
    first, second = _lines(stream)
    assert first["message"] == "job 12 claimed" and first["level"] == "INFO"
    assert first["job_id"] == 12 and first["patient_id"] == 3
    assert str(first["ts"]).endswith("+00:00") and first["logger"] == logger.name
    assert second["message"] == "two\nlines" and second["level"] == "WARNING"


def test_patient_fields_recordings_and_credentials_are_redacted(
        captured: tuple[logging.Logger, io.StringIO]) -> None:
    logger, stream = captured
    logger.info("patient stored", extra={"patient_id": 5, "code": CODE, "birth_year": 1979,
                                         "notes": f"{CODE} fell", "angle_deg": [1.0, 2.0],
                                         "password": "hunter22", "token": "nmesd_x"})
    (line,) = _lines(stream)
    assert line["patient_id"] == 5
    for key in ("code", "birth_year", "notes", "angle_deg", "password", "token"):
        assert line[key] == logs.REDACTED
    raw = stream.getvalue()
    assert CODE not in raw and "hunter22" not in raw and "1979" not in raw


def test_query_strings_are_cut_from_access_lines(
        captured: tuple[logging.Logger, io.StringIO]) -> None:
    logger, stream = captured
    record = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1,
                               '%s - "%s %s HTTP/%s" %d', ("127.0.0.1:5000", "GET",
                                                           f"/patients?q={CODE}", "1.1", 200),
                               None)
    logger.handle(record)
    logger.info("redirect to /patients?q=%s&page=2", CODE)
    access, text_line = _lines(stream)
    assert access["message"] == '127.0.0.1:5000 - "GET /patients HTTP/1.1" 200'
    assert text_line["message"] == "redirect to /patients?[redacted]"
    assert CODE not in stream.getvalue()


def test_database_errors_lose_the_values_they_quote(
        captured: tuple[logging.Logger, io.StringIO], tmp_path: Path) -> None:
    """A real IntegrityError (a second patient with the same code) logged with its traceback."""
    from nmes_cli.serve_cmd import migrate

    url = f"sqlite:///{tmp_path / 'logs.sqlite3'}"
    migrate(url)
    engine = make_engine(url)
    logger, stream = captured
    with make_sessionmaker(engine)() as db:
        clinic = accounts.create_clinic(db, name="C")
        patients.create_patient(db, clinic_id=clinic.id, fields={"code": CODE,
                                                                  "condition": "sci"})
        db.flush()
        from backend.models import Patient

        db.add(Patient(clinic_id=clinic.id, code=CODE, condition="sci"))
        with pytest.raises(IntegrityError) as caught:
            db.flush()
        assert CODE in str(caught.value)  # SQLAlchemy quotes the parameters ...
        try:
            raise caught.value
        except IntegrityError:
            logger.exception("could not store: %s", caught.value)
    engine.dispose()
    (line,) = _lines(stream)
    assert "[parameters: [redacted]]" in str(line["message"])
    assert "IntegrityError" in str(line["exception"])
    assert CODE not in stream.getvalue()  # ... the log does not


def test_postgres_key_details_are_scrubbed() -> None:
    message = ('duplicate key value violates unique constraint "uq_patients_clinic_id_code"\n'
               f"DETAIL:  Key (clinic_id, code)=(1, {CODE}) already exists.")
    scrubbed = logs.scrub(message)
    assert CODE not in scrubbed
    assert "Key (clinic_id, code)=([redacted]) already exists." in scrubbed


def test_text_format_is_scrubbed_too() -> None:
    stream = io.StringIO()
    config = logs.log_config("INFO", "text")
    config["handlers"]["default"]["stream"] = stream
    config["loggers"] = {}  # the root logger only: leave uvicorn's and celery's alone here
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    logging.config.dictConfig(config)
    try:
        logging.getLogger("nmes.test.text").info("GET /api/v1/patients?q=%s", CODE)
    finally:
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])
    assert re.search(r"INFO nmes\.test\.text: GET /api/v1/patients\?\[redacted\]$",
                     stream.getvalue().strip())
    assert CODE not in stream.getvalue()


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="NMES_LOG_FORMAT"):
        logs.log_config("INFO", "xml")
    with pytest.raises(ValueError, match="NMES_LOG_LEVEL"):
        logs.log_config("LOUD", "json")


@pytest.mark.slow  # nmes serve as a process
def test_nmes_serve_writes_json_lines_without_the_search_terms(
        processes: Processes, tmp_path: Path) -> None:
    """The real server: access and startup lines are JSON; a patient search leaves no code."""
    url = f"sqlite:///{tmp_path / 'serve.sqlite3'}"
    env = base_env(DATABASE_URL=url, NMES_DATA_DIR=str(tmp_path), NMES_LOG_FORMAT="json",
                   SECRET_KEY="log-test-secret")
    assert processes.start("migrate", nmes("migrate"), env).wait(timeout=120) == 0
    port = free_port()
    processes.start("api", nmes("serve", "--no-migrate", "--no-worker", "--port", str(port)), env)
    processes.wait_http("api", f"http://127.0.0.1:{port}/healthz")
    r = httpx.get(f"http://127.0.0.1:{port}/api/v1/patients?q={CODE}", timeout=10)
    assert r.status_code == 401
    processes.wait_log("api", "/api/v1/patients")
    processes.stop_all()
    lines = [json.loads(line) for line in processes.log("api").splitlines() if line.strip()]
    access = [x for x in lines if x["logger"] == "uvicorn.access"]
    assert any("GET /api/v1/patients HTTP/1.1" in str(x["message"]) for x in access), lines
    assert any(x["logger"] == "uvicorn.error" for x in lines)  # startup lines, same format
    assert CODE not in processes.log("api")
