"""The layer contracts of `make lint` (import-linter, pyproject.toml) hold and can fail."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tests.support import REPO_ROOT

PACKAGES = ("nmes", "nmes_cli", "backend", "workers", "bridge")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def lint(root: Path) -> subprocess.CompletedProcess[str]:
    """lint-imports with the project's contracts on the packages under ``root``."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([str(LINT_IMPORTS), "--config", str(root / "pyproject.toml"),
                           "--no-cache"], cwd=root, env=env, capture_output=True, text=True,
                          timeout=120, check=False)


@pytest.fixture(scope="module")
def copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The packages and pyproject.toml copied to a temporary folder."""
    root = tmp_path_factory.mktemp("layers")
    for name in PACKAGES:
        shutil.copytree(REPO_ROOT / name, root / name,
                        ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO_ROOT / "pyproject.toml", root / "pyproject.toml")
    return root


def _add_import(root: Path, module: str, line: str) -> None:
    path = root / (module.replace(".", "/") + ".py")
    path.write_text(path.read_text() + f"\n\ndef _violation() -> None:\n    {line}\n")


@pytest.mark.slow  # lint-imports on the checkout: what make lint (and make test) runs first
def test_the_layers_hold_on_the_checkout() -> None:
    out = lint(REPO_ROOT)
    assert out.returncode == 0, out.stdout[-3000:]
    assert verdicts(out.stdout) == dict.fromkeys(contract_names(), "KEPT")


@pytest.mark.parametrize(("module", "line", "contract"), [
    ("nmes.metrics", "import backend.models", "science core"),
    ("backend.services.jobs", "from workers import steps", "does not import the workers"),
    ("bridge.plan", "import backend.settings", "bridge does not import"),
    ("backend.services.sessions", "from backend.services import flows",
     "no import circle"),
])
# lint-imports on a copy of the tree per contract; make lint runs the contracts on the checkout
@pytest.mark.slow
def test_a_violation_breaks_its_contract(copy: Path, module: str, line: str,
                                         contract: str) -> None:
    original = (copy / (module.replace(".", "/") + ".py")).read_text()
    _add_import(copy, module, line)
    try:
        out = lint(copy)
    finally:
        (copy / (module.replace(".", "/") + ".py")).write_text(original)
    assert out.returncode != 0, out.stdout[-3000:]
    named = [name for name in contract_names() if contract in name]
    assert len(named) == 1
    # (others may break too: an import into the science core reaches whatever imports it)
    assert verdicts(out.stdout)[named[0]] == "BROKEN", out.stdout[-3000:]


def contract_names() -> list[str]:
    """The names of the contracts in pyproject.toml."""
    config = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
    return [c["name"] for c in config["tool"]["importlinter"]["contracts"]]


def verdicts(stdout: str) -> dict[str, str]:
    """KEPT or BROKEN per contract name, from lint-imports' summary (which wraps lines)."""
    text = " ".join(stdout.split())
    found = {}
    for name in contract_names():
        for verdict in ("KEPT", "BROKEN"):
            if f"{' '.join(name.split())} {verdict}" in text:
                found[name] = verdict
    return found
