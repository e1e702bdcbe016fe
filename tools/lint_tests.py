"""Find tests that cannot fail: run by ``make lint`` (issue 29, outcome 5).

Two checks on the test files (``test_*.py``) under the folders given (default ``tests``):

* **assert-free test functions**: a ``test_*`` function (module level or in a ``Test*`` class)
  whose body holds no ``assert``, no ``pytest.raises`` / ``pytest.warns`` / ``pytest.fail``,
  no ``raise``, and no call of an assertion helper: a callee whose name starts with
  ``assert`` / ``check_`` / ``expect_`` / ``verify_`` (``np.testing.assert_array_equal``,
  ``check_schema``), or a function of the same module that itself asserts (followed through
  such helpers).
* **always-true comparisons**: ``q >= 0`` or ``0 <= q`` (a single comparison, not a chained
  bound such as ``0 <= q <= 1``) where ``q`` is non-negative by construction: ``len(...)``,
  ``abs(...)``, ``np.abs`` / ``np.std`` / ``np.linalg.norm`` / ``np.count_nonzero`` / ``.std()``
  / ``.count(...)`` / ``.size``, or a name, attribute or string key that reads as a count, a
  size, a spread or an absolute value (``n_runs``, ``runs_near``, ``std_deg``,
  ``rmse_log_sd``, ``abs_error``). Such a clause passes whatever the code does; check the
  value itself (its finiteness, an upper bound, the number it must equal).

Usage: ``python tools/lint_tests.py [PATH ...]``; prints ``path:line: message`` per finding
and exits 1 if there is any.
"""

from __future__ import annotations

import ast
import re
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

ASSERTION_PREFIXES = ("assert", "check_", "expect_", "verify_")
"""Names of callees that count as an assertion (``np.testing.assert_allclose``,
``check_report``): a helper that checks must say so in its name."""

PYTEST_CHECKS = frozenset({"raises", "warns", "fail", "deprecated_call"})
"""``pytest.<name>`` calls that are an assertion."""

NON_NEGATIVE_CALLS = frozenset({"len", "abs", "fabs", "std", "nanstd", "norm", "count",
                                "count_nonzero", "var", "nanvar", "hypot", "sqrt"})
"""Callees (a name or an attribute's last part) whose result is never negative."""

NON_NEGATIVE_NAME = re.compile(
    r"(^|_)(n|num|count|counts|len|length|size|sizes|std|stds|sd|sds|var|abs|norm|runs)(_|$)",
    re.IGNORECASE)
"""Parts of a name (split at ``_``) that say a count, size, spread or absolute value:
``n_runs``, ``runs_near``, ``std_deg``, ``rmse_log_sd``, ``abs_rmse_error_deg``."""

NON_NEGATIVE_ATTRS = frozenset({"size", "nbytes", "ndim"})
"""Attributes that are never negative (``arr.size``)."""


@dataclass(frozen=True)
class Finding:
    """One test that cannot fail, where it is and why."""

    path: str
    line: int
    message: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.message}"


def _callee_name(call: ast.Call) -> str:
    """The called name's last part: ``np.testing.assert_allclose`` -> ``assert_allclose``."""
    func = call.func
    if isinstance(func, ast.Name):
        return func.id
    if isinstance(func, ast.Attribute):
        return func.attr
    return ""


def _is_pytest_check(call: ast.Call) -> bool:
    func = call.func
    return (isinstance(func, ast.Attribute) and func.attr in PYTEST_CHECKS
            and isinstance(func.value, ast.Name) and func.value.id == "pytest")


def _checks(node: ast.AST, asserting_helpers: set[str]) -> bool:
    """Whether ``node``'s body holds an assertion (see the module's docstring)."""
    for sub in ast.walk(node):
        if isinstance(sub, ast.Assert | ast.Raise):
            return True
        if isinstance(sub, ast.Call):
            name = _callee_name(sub)
            if (_is_pytest_check(sub) or name.lower().startswith(ASSERTION_PREFIXES)
                    or name in asserting_helpers):
                return True
    return False


def _module_functions(tree: ast.Module) -> dict[str, ast.FunctionDef | ast.AsyncFunctionDef]:
    """The module's functions and its classes' methods, by name (the helpers a test calls)."""
    found: dict[str, ast.FunctionDef | ast.AsyncFunctionDef] = {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            found[node.name] = node
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.FunctionDef | ast.AsyncFunctionDef):
                    found.setdefault(item.name, item)
    return found


def _asserting_helpers(tree: ast.Module) -> set[str]:
    """Names of the module's non-test functions that assert, directly or through another."""
    functions = {name: f for name, f in _module_functions(tree).items()
                 if not name.startswith("test")}
    asserting: set[str] = set()
    changed = True
    while changed:  # a fixed point: a helper calling an asserting helper asserts too
        changed = False
        for name, f in functions.items():
            if name not in asserting and _checks(f, asserting):
                asserting.add(name)
                changed = True
    return asserting


def _test_functions(tree: ast.Module) -> Iterator[ast.FunctionDef | ast.AsyncFunctionDef]:
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name.startswith(
                "test"):
            yield node
        elif isinstance(node, ast.ClassDef) and node.name.startswith("Test"):
            for item in node.body:
                if (isinstance(item, ast.FunctionDef | ast.AsyncFunctionDef)
                        and item.name.startswith("test")):
                    yield item


def _non_negative(node: ast.expr) -> str | None:
    """Why ``node`` is non-negative by construction, or None if it may be negative."""
    if isinstance(node, ast.Call):
        name = _callee_name(node)
        if name in NON_NEGATIVE_CALLS:
            return f"{name}(...) is never negative"
        return None
    if isinstance(node, ast.Subscript):
        key = node.slice
        if isinstance(key, ast.Constant) and isinstance(key.value, str):
            return _named(key.value)
        return None
    if isinstance(node, ast.Attribute):
        if node.attr in NON_NEGATIVE_ATTRS:
            return f".{node.attr} is never negative"
        return _named(node.attr)
    if isinstance(node, ast.Name):
        return _named(node.id)
    return None


def _named(name: str) -> str | None:
    if NON_NEGATIVE_NAME.search(name):
        return f"{name!r} reads as a count, size, spread or absolute value"
    return None


def _is_zero(node: ast.expr) -> bool:
    return (isinstance(node, ast.Constant) and not isinstance(node.value, bool)
            and isinstance(node.value, int | float) and node.value == 0)


def _always_true(compare: ast.Compare) -> str | None:
    """Why a single ``q >= 0`` / ``0 <= q`` comparison always holds, or None."""
    if len(compare.ops) != 1:  # a chained bound (0 <= q <= hi) can fail on its other side
        return None
    op, left, right = compare.ops[0], compare.left, compare.comparators[0]
    if isinstance(op, ast.GtE) and _is_zero(right):
        return _non_negative(left)
    if isinstance(op, ast.LtE) and _is_zero(left):
        return _non_negative(right)
    return None


def lint_source(source: str, path: str = "<string>") -> list[Finding]:
    """The findings in one test module's source (see the module's docstring)."""
    tree = ast.parse(source, filename=path)
    findings: list[Finding] = []
    helpers = _asserting_helpers(tree)
    for test in _test_functions(tree):
        if not _checks(test, helpers):
            findings.append(Finding(path, test.lineno, f"{test.name} asserts nothing (no "
                                    "assert, pytest.raises/fail or assert_/check_/expect_ "
                                    "helper): it cannot fail"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            why = _always_true(node)
            if why is not None:
                findings.append(Finding(path, node.lineno, f"always-true comparison "
                                        f"{ast.unparse(node)!r}: {why}"))
    return sorted(findings, key=lambda f: (f.path, f.line))


def find_test_files(paths: Iterable[Path]) -> Iterator[Path]:
    """The ``test_*.py`` files under ``paths`` (files or folders), sorted."""
    for path in paths:
        if path.is_file():
            yield path
        else:
            yield from sorted(p for p in path.rglob("test_*.py") if ".venv" not in p.parts)


def main(argv: list[str] | None = None) -> int:
    """Lint the test files under the paths of ``argv`` (default ``tests``); 1 if any finding."""
    args = sys.argv[1:] if argv is None else argv
    findings = [f for path in find_test_files(Path(a) for a in (args or ["tests"]))
                for f in lint_source(path.read_text(), str(path))]
    for finding in findings:
        print(finding)
    if findings:
        print(f"{len(findings)} test(s) that cannot fail", file=sys.stderr)
    return 1 if findings else 0


if __name__ == "__main__":
    sys.exit(main())
