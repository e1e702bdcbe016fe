"""Fixtures shared by every test tier."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"
RECORDINGS_DIR = SHARED_DIR / "data" / "eaai2021-recordings"


@pytest.fixture(scope="session")
def recordings_dir() -> Path:
    """Folder of the study's real recordings (cited test fixture, see its README)."""
    if not RECORDINGS_DIR.is_dir():
        pytest.fail(f"the study's recordings are missing: {RECORDINGS_DIR}")
    return RECORDINGS_DIR


@pytest.fixture(scope="session")
def recordings_index(recordings_dir: Path) -> list[dict[str, Any]]:
    """Entries of the recordings' index.json: file, subject, gains, RMSE recomputed."""
    return json.loads((recordings_dir / "index.json").read_text())  # type: ignore[no-any-return]
