"""Fixtures of the bridge tests: the rig of :mod:`tests.bridge.rig`, the live backend."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from tests.bridge.rig import Rig

if TYPE_CHECKING:
    from tests.bridge.live_backend import LiveBackend


@pytest.fixture
def rig(tmp_path: Path) -> Rig:
    """A simulated chair on a simulated clock."""
    return Rig(tmp_path)


@pytest.fixture
def backend(tmp_path: Path) -> Iterator[LiveBackend]:
    """The real backend in a uvicorn subprocess on SQLite in ``tmp_path`` (slow tests)."""
    from tests.bridge.live_backend import LiveBackend  # the backend's imports: only when used

    live = LiveBackend(tmp_path)
    live.start()
    yield live
    live.close()
