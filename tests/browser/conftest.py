"""Fixtures of the UI tests.

The server-side page tests reuse the API test fixtures (the app on a migrated database and
the two-clinic ``world``); the Playwright tests (marked ``browser``) start the real server,
worker and simulated bridge as subprocesses (see :mod:`tests.browser.stack`).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.api.world import (  # noqa: F401  (fixtures of this folder)
    _clean,
    app,
    database_url,
    db,
    migrated_url,
    password_hash,
    world,
)
from tests.browser.stack import SHOTS_ENV


@pytest.fixture(scope="session")
def shots_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Folder of the screenshots: ``$NMES_UI_SCREENSHOTS``, else one under pytest's temp dir."""
    chosen = os.environ.get(SHOTS_ENV)
    return Path(chosen) if chosen else tmp_path_factory.mktemp("ui-screenshots")
