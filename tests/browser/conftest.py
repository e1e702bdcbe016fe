"""Fixtures of the UI tests.

The server-side page tests reuse the API test fixtures (the app on a migrated database and
the two-clinic ``world``); the Playwright tests (marked ``browser``) start the real server,
worker and simulated bridge as subprocesses (see :mod:`tests.browser.stack`).
"""

from __future__ import annotations

from tests.api.world import (  # noqa: F401  (fixtures of this folder)
    _clean,
    app,
    database_url,
    db,
    migrated_url,
    password_hash,
    world,
)
