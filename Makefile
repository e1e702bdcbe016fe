# Two commands: `make demo` and `make test`. Both create .venv and install what they need.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEV_STAMP := $(VENV)/.installed-dev
# The CPU build of torch lies on this kind of machine's disk; elsewhere pip finds it on PyPI.
# torch goes in first, pinned, so that nothing later can pull a CUDA build.
TORCH_WHEELS := $(wildcard /opt/wheels)
PIP := $(BIN)/pip install -q $(if $(TORCH_WHEELS),--find-links $(TORCH_WHEELS))

.PHONY: install install-dev demo test test-fast test-postgres lint clean

# Two pytest-xdist workers; the tests that share a module-scoped fixture stay on one of them
# (tests/conftest.py marks them), so an expensive fixture is built once, not once a worker.
XDIST := -n 2 --dist loadgroup

# Python's bytecode caches (__pycache__, ignored by git) on, even where the environment turns
# them off: without them every process (each pytest worker, each server a test starts, nmes
# demo's API, worker and bridge) compiles torch, numpy, FastAPI and the project again.
unexport PYTHONDONTWRITEBYTECODE

# the runtime (what `make demo` needs); the dev tools come on top for `make test`
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(PIP) "torch==2.13.0"
	$(PIP) -e .
	touch $(STAMP)

$(DEV_STAMP): $(STAMP)
	$(PIP) -e ".[dev]"
	touch $(DEV_STAMP)

install: $(STAMP)

install-dev: $(DEV_STAMP)

demo: $(STAMP)
	$(BIN)/nmes demo

test: lint
	$(BIN)/pytest $(XDIST) -q

test-fast: $(DEV_STAMP)
	$(BIN)/pytest $(XDIST) -q -m "not slow and not postgres and not browser"

# The PostgreSQL + Redis tier (servers on 127.0.0.1; see .ci/run and docs/deploy.md)
NMES_TEST_DATABASE_URL ?= postgresql+psycopg://postgres@127.0.0.1:5432/test
NMES_TEST_REDIS_URL ?= redis://127.0.0.1:6379/0
test-postgres: $(DEV_STAMP)
	NMES_TEST_DATABASE_URL=$(NMES_TEST_DATABASE_URL) NMES_TEST_REDIS_URL=$(NMES_TEST_REDIS_URL) \
		$(BIN)/pytest $(XDIST) -q -m "not browser" tests/api
	NMES_TEST_DATABASE_URL=$(NMES_TEST_DATABASE_URL) NMES_TEST_REDIS_URL=$(NMES_TEST_REDIS_URL) \
		$(BIN)/pytest $(XDIST) -q -m postgres --ignore=tests/api tests; \
		code=$$?; [ $$code -eq 0 ] || [ $$code -eq 5 ]

# ruff, mypy, the import layers, and tests that cannot fail (tools/lint_tests.py: an
# assert-free test function, an always-true `len(x) >= 0`)
lint: $(DEV_STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports
	$(BIN)/python tools/lint_tests.py tests

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache
