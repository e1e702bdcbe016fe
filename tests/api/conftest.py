"""Fixtures of the API tests (defined in :mod:`tests.api.world`, with the helpers tests import)."""

from tests.api.world import (  # noqa: F401  (fixtures of this folder)
    _clean,
    app,
    database_url,
    db,
    migrated_url,
    password_hash,
    world,
)
