"""Property-based run of schemathesis over every operation of the OpenAPI document.

Authenticated as an admin (browser cookie + CSRF) or as the run's device (device routes).
Checks: no 5xx, and every documented answer matches its schema. Examples per operation are
kept modest so that the whole run stays well under a minute.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    response_schema_conformance,
)

from backend.auth import (  # noqa: E402
    CSRF_COOKIE,
    CSRF_HEADER,
    SESSION_COOKIE,
    token_digest,
)
from backend.models import Device, User, WebSession, utcnow  # noqa: E402
from tests.api.world import World  # noqa: E402

pytestmark = pytest.mark.slow


MAX_EXAMPLES = 6


def _auth(case: Any, world: World) -> tuple[dict[str, str], dict[str, str]]:
    if case.path.startswith("/api/v1/device/"):
        return {"Authorization": f"Bearer {world.tokens['device']}"}, {}
    admin = world.client("admin")
    csrf = admin.cookies[CSRF_COOKIE]
    return {CSRF_HEADER: csrf}, {SESSION_COOKIE: admin.cookies[SESSION_COOKIE],
                                 CSRF_COOKIE: csrf}


PATH_IDS = {"patient_id": "patient", "session_id": "session", "run_id": "run",
            "user_id": "other_clinician", "device_id": "other_device"}


def _restore_credentials(world: World) -> None:
    """Undo what a fuzzed admin call may have done to the callers (revoke, deactivate...)."""
    admin = world.client("admin")
    with world.app.state.sessionmaker() as db:
        user = db.get(User, world.ids["admin"])
        assert user is not None
        user.is_active, user.role = True, "admin"
        device = db.get(Device, world.ids["device"])
        assert device is not None
        device.revoked_at, device.token_hash = None, token_digest(world.tokens["device"])
        db.merge(WebSession(token_hash=token_digest(admin.cookies[SESSION_COOKIE]),
                            user_id=user.id, csrf_token=admin.cookies[CSRF_COOKIE],
                            expires_at=utcnow() + dt.timedelta(hours=1)))
        db.commit()


def _check_operation(operation: Any, world: World) -> None:
    _restore_credentials(world)

    @given(case=operation.as_strategy())
    @settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    def run(case: Any) -> None:
        for name, key in PATH_IDS.items():  # reach real objects; bodies and queries fuzzed
            if case.path_parameters and name in case.path_parameters:
                case.path_parameters[name] = world.ids[key]
        if case.query and "wait_s" in case.query:
            case.query["wait_s"] = 0  # long polls: do not wait in a fuzzing run
        headers, cookies = _auth(case, world)
        response = case.call(headers=headers, cookies=cookies)
        case.validate_response(response, checks=[not_a_server_error,
                                                 response_schema_conformance,
                                                 content_type_conformance])

    run()


def test_api_conforms_to_its_schema(world: World) -> None:
    """Every operation (the pytest plugin of schemathesis does not load under pytest 9)."""
    schema = schemathesis.openapi.from_asgi("/openapi.json", world.app)
    failures, checked = [], 0
    for result in schema.get_all_operations():
        operation = result.ok()
        if operation.path.endswith(("/live", "/logout")):
            continue  # an open-ended stream / the end of the caller's own session
        checked += 1
        try:
            _check_operation(operation, world)
        except Exception as exc:  # collect every operation's failure, then report them all
            failures.append(f"{operation.label}: {type(exc).__name__}: {str(exc)[:1500]}")
    assert checked > 50
    assert not failures, "\n\n".join(failures)
