# The lint steps of `make lint`, before each commit (`pip install pre-commit && pre-commit
# install`; `pre-commit run --all-files` for the whole tree). Local hooks only: they call the
# tools of the checkout's .venv (`make install-dev`), at the versions pyproject.toml pins, and
# fetch nothing. tests/unit/test_lint_tests.py checks that they match the Makefile's lint target.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy (the packages of pyproject.toml's [tool.mypy])
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
      - id: lint-imports
        name: lint-imports (the import layers)
        entry: .venv/bin/lint-imports
        language: system
        types: [python]
        pass_filenames: false
      - id: lint-tests
        name: tests that cannot fail (tools/lint_tests.py)
        entry: .venv/bin/python tools/lint_tests.py
        language: system
        files: ^tests/.*test_[^/]*\.py$
