# Setup is idempotent: a second run skips what is already installed.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test test-fast lint demo clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# torch first and pinned: an unpinned torch would pull a CUDA build of several GB.
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The tests not marked slow: under 3 minutes on 2 cores (docs/development.md).
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow and not nuscenes"

# Lint, format check, types (mypy checks the packages [tool.mypy] names in pyproject.toml), and
# the import layers (lint-imports reads its contracts from the project's import-linter config).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports

demo: $(STAMP)
	$(BIN)/gptdriver demo --out runs/demo

clean:
	rm -rf $(VENV)
