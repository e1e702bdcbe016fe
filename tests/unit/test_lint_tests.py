"""tools/lint_tests.py (run by ``make lint``): it finds tests that cannot fail, and only those."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import textwrap
from pathlib import Path
from types import ModuleType

import pytest

from tests.support import REPO_ROOT

LINT = REPO_ROOT / "tools" / "lint_tests.py"


@pytest.fixture(scope="module")
def lint() -> ModuleType:
    spec = importlib.util.spec_from_file_location("lint_tests", LINT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["lint_tests"] = module  # dataclasses look the module up by name
    spec.loader.exec_module(module)
    return module


def findings(lint: ModuleType, source: str) -> list[tuple[int, str]]:
    return [(f.line, f.message) for f in lint.lint_source(textwrap.dedent(source), "t.py")]


def test_an_assert_free_test_is_found(lint: ModuleType) -> None:
    found = findings(lint, """
        import numpy as np

        def test_runs_without_checking():
            result = sorted([3, 1, 2])
            print(result)

        class TestAClass:
            def test_method_without_assert(self):
                np.sort([1, 2])
    """)
    assert [line for line, _ in found] == [4, 9]
    assert "test_runs_without_checking asserts nothing" in found[0][1]
    assert "test_method_without_assert asserts nothing" in found[1][1]


def test_asserts_raises_and_assertion_helpers_count(lint: ModuleType) -> None:
    assert findings(lint, """
        import numpy as np
        import pytest

        def _check_shape(x):
            assert x.shape == (2,)

        def _indirect(x):  # asserts through another helper of the module
            _check_shape(x)

        def test_assert():
            assert sorted([2, 1]) == [1, 2]

        def test_raises():
            with pytest.raises(ValueError):
                int("x")

        def test_fail():
            pytest.fail("not yet")

        def test_numpy_helper():
            np.testing.assert_array_equal([1], [1])

        def test_named_helpers(client):
            check_report(client)
            expect_ok(client)
            verify_rows(client)

        def test_module_helper():
            _indirect(np.zeros(2))

        def helper_that_prints():  # not a test: no finding
            print("hello")
    """) == []


def test_a_call_of_a_helper_that_does_not_assert_is_not_an_assertion(lint: ModuleType) -> None:
    found = findings(lint, """
        def _run(x):
            return x + 1

        def test_calls_a_helper_only():
            _run(1)
    """)
    assert [line for line, _ in found] == [5]


@pytest.mark.parametrize("clause", [
    "len(rows) >= 0", "abs(error_deg) >= 0", "np.abs(error_deg) >= 0", "x.std() >= 0",
    "np.std(x) >= 0", "0 <= len(rows)", "best['runs_near'] >= 0", "std_deg >= 0",
    "out.rmse_log_sd >= 0", "n_runs >= 0", "summary['abs_rmse_error_deg'] >= 0",
    "arr.size >= 0", "run_count >= 0.0", "np.count_nonzero(mask) >= 0",
])
def test_an_always_true_comparison_is_found(lint: ModuleType, clause: str) -> None:
    found = findings(lint, f"""
        def test_it(rows, error_deg, x, best, std_deg, out, n_runs, summary, arr, run_count,
                    mask):
            assert {clause}
    """)
    assert len(found) == 1 and found[0][0] == 4 and "always-true comparison" in found[0][1], found


@pytest.mark.parametrize("clause", [
    "len(rows) >= 1", "error_deg >= 0", "mean_deg >= 0", "0 <= std_deg <= 90",
    "abs(error_deg) <= 0.5", "len(rows) > 0", "np.min(x) >= 0", "ok.sum() >= 2",
    "std_deg > 0",
])
def test_a_comparison_that_can_fail_is_left_alone(lint: ModuleType, clause: str) -> None:
    assert findings(lint, f"""
        def test_it(rows, error_deg, mean_deg, std_deg, x, ok):
            assert {clause}
    """) == []


def test_the_command_fails_on_a_bad_file_and_passes_on_a_good_one(tmp_path: Path) -> None:
    bad = tmp_path / "test_bad.py"
    bad.write_text("def test_nothing():\n    x = [1]\n    assert len(x) >= 0\n")
    good = tmp_path / "test_good.py"
    good.write_text("def test_something():\n    assert [1] == [1]\n")
    run = subprocess.run([sys.executable, str(LINT), str(tmp_path)], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 1
    assert f"{bad}:3: always-true comparison 'len(x) >= 0'" in run.stdout
    assert "test_good.py" not in run.stdout
    bad.unlink()
    ok = subprocess.run([sys.executable, str(LINT), str(tmp_path)], capture_output=True,
                        text=True, timeout=60)
    assert ok.returncode == 0 and ok.stdout == "", ok.stdout


def _tool(command: str) -> str:
    """The program a lint command runs (``python tools/x.py``: the script)."""
    words = command.replace("$(BIN)", ".venv/bin").split()
    return words[1] if words[0].endswith("/python") else words[0]


def test_the_pre_commit_hooks_are_the_lint_steps_of_the_makefile() -> None:
    import yaml

    makefile = (REPO_ROOT / "Makefile").read_text().splitlines()
    start = makefile.index("lint: $(DEV_STAMP)") + 1
    recipe = []
    for line in makefile[start:]:
        if not line.startswith("\t"):
            break
        recipe.append(line.strip())
    config = yaml.safe_load((REPO_ROOT / ".pre-commit-config.yaml").read_text())
    assert [r["repo"] for r in config["repos"]] == ["local"]  # nothing fetched
    hooks = config["repos"][0]["hooks"]
    assert all(h["language"] == "system" for h in hooks)
    assert sorted(_tool(h["entry"]) for h in hooks) == sorted(_tool(c) for c in recipe)
    assert len(recipe) == 4
