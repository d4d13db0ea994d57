# phrilab: `make run` starts the station on the embedded defaults, `make test` runs the whole suite.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.phrilab-installed

.PHONY: run test test-fast lint system-deps franka-sim bench clean

# Create or refresh the virtual environment whenever the pins change.
$(STAMP): pyproject.toml requirements.lock
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -r requirements.lock
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	@touch $(STAMP)

run: $(STAMP)
	$(BIN)/phrilab serve

# Debian's Chromium (browser tests) and PostgreSQL (the second database backend).
system-deps:
	@bash scripts/system-deps.sh

# The test robot for the franka tests: franka-sim in its own pinned environment (docs/robots.md).
franka-sim:
	@PYTHON=$(PYTHON) bash scripts/franka-sim-env.sh

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

test: $(STAMP) system-deps franka-sim lint
	$(BIN)/pytest

# The fast set, for a developer's edit-test cycle.
test-fast: $(STAMP) lint
	$(BIN)/pytest -m "not slow and not browser and not postgres"

bench: $(STAMP)
	$(BIN)/phrilab bench all

clean:
	rm -rf $(VENV) .venv-franka-sim .pytest_cache .mypy_cache .ruff_cache build *.egg-info
