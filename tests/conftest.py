"""Fixtures shared by every test tier."""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.support import PG_ENV, REPO_ROOT
from tests.support.processes import Processes

# The protocol's 3 min rest between runs is the rule's own tests' business (they set their
# clinic's rest); every other test plans runs back to back (servers it starts inherit this).
os.environ.setdefault("NMES_REST_BETWEEN_RUNS_S", "0")

SHARED_DIR = REPO_ROOT.parent / "shared"
# NMES_RECORDINGS_DIR: for a checkout that is not next to shared/ (a git worktree elsewhere)
RECORDINGS_DIR = Path(os.environ.get("NMES_RECORDINGS_DIR")
                      or SHARED_DIR / "data" / "eaai2021-recordings")


CHECKOUT_DATA_DIR = REPO_ROOT / "var"
"""The app's default data dir (``NMES_DATA_DIR``) in the checkout: tests never write there."""
_BEFORE = pytest.StashKey[set[str]]()


def checkout_files() -> set[str]:
    """Files and folders under the checkout's ``var/`` and untracked files git does not ignore
    (paths relative to the checkout)."""
    found = {str(p.relative_to(REPO_ROOT)) for p in CHECKOUT_DATA_DIR.rglob("*")}
    try:
        listed = subprocess.run(["git", "ls-files", "--others", "--exclude-standard", "-z"],
                                cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):  # no git: var/ alone
        return found
    if listed.returncode == 0:  # else not a git checkout (an sdist): var/ alone
        found.update(f for f in listed.stdout.split("\0") if f)
    return found


def pytest_sessionstart(session: pytest.Session) -> None:
    """Note what the checkout holds before the tests (in the controller process only)."""
    if not hasattr(session.config, "workerinput"):
        session.config.stash[_BEFORE] = checkout_files()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Fail the run if the tests created files or folders under the checkout's ``var/`` or untracked
    files."""
    before = session.config.stash.get(_BEFORE, None)
    if before is None:
        return
    created = sorted(checkout_files() - before)
    if not created:
        return
    shown = "\n  ".join(created[:20]) + ("\n  ..." if len(created) > 20 else "")
    session.config.get_terminal_writer().line(
        f"\nthe test run created {len(created)} path(s) in the checkout (tests must write "
        f"under tmp_path; or another process wrote there meanwhile):\n  {shown}", red=True)
    if session.exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip the tests marked ``postgres`` (in every tier) without the env variable; keep the
    tests that share a module-scoped fixture on one pytest-xdist worker."""
    group_by_module_fixture(items)
    if os.environ.get(PG_ENV):
        return
    skip = pytest.mark.skip(reason=f"needs PostgreSQL ({PG_ENV})")
    for item in items:
        if "postgres" in item.keywords:
            item.add_marker(skip)


def group_by_module_fixture(items: list[pytest.Item]) -> None:
    """Mark every test that uses a module-scoped fixture ``xdist_group(<its module>)``.

    Under ``pytest -n 2 --dist loadgroup`` (make test, make test-fast) the tests of one group
    run on one worker, so a module's expensive fixture (a stack of servers and a browser, two
    simulated study sessions, eight trainings on the recordings) is built once, not once per
    worker that happens to draw one of its tests; the other tests are spread one by one.
    """
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        if any(defs and defs[-1].scope == "module"
               for name, defs in info.name2fixturedefs.items() if name in item.fixturenames):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))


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


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    """Subprocesses of the test (logs under its tmp dir), stopped at its end."""
    with Processes(tmp_path) as procs:
        yield procs
