# The two commands of the README: `make run` (train on the default SQLite file) and
# `make test` (lint, type check, the whole suite). Both set everything up first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: install run test lint check-learning clean

install: $(STAMP)

# torch first, pinned to the CPU build on this disk; the package itself declares a range.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: install
	$(BIN)/mddpg train --algo multi --env Pendulum-v1 --agents 3

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy mddpg_cli

test: lint
	$(BIN)/pytest

check-learning: install
	$(BIN)/python experiments/check_learning.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
