"""Fixtures of the integration tests: the stacks of :mod:`tests.integration.stack`."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.integration.stack import STACKS, Stack, make_stack


@pytest.fixture(params=STACKS)
def stack(request: pytest.FixtureRequest, tmp_path: Path, worker_id: str) -> Iterator[Stack]:
    """Each stack in turn."""
    yield from make_stack(request.param, tmp_path, worker_id)


@pytest.fixture
def embedded(tmp_path: Path, worker_id: str) -> Iterator[Stack]:
    """The embedded stack only (no worker needed, or behaviour that is the same on both)."""
    yield from make_stack("embedded", tmp_path, worker_id)
