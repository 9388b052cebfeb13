# The two commands of the README: `make run` (train on the default SQLite file) and
# `make test` (lint, type check, the docs site built with --strict, the whole suite).
# Both set everything up first. `make docs` serves the docs site (docs/, mkdocs.yml).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
# Off-screen MuJoCo rendering (EGL with Mesa's software renderer), the PostgreSQL
# server the tests start on a loopback port, and the C++ compiler torch.compile's
# inductor builds the compiled update with, and the headless Chromium (with its driver)
# the dashboard's browser test runs.
SYSTEM_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri postgresql g++ chromium chromium-driver

.PHONY: install system-deps run test lint docs docs-build check-learning check-halfcheetah check-bf16 check-bf16-parts check-reports sample paper paper-report paper-adapt tune bench study-rates bench-update bench-bf16 bench-grid bench-scale bench-install clean

install: system-deps $(STAMP)

system-deps:
	@command -v dpkg >/dev/null || { echo "not Debian: install EGL (Mesa), PostgreSQL, a C++ compiler and Chromium with chromedriver yourself"; exit 0; }; \
	missing=$$(for p in $(SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ]; then \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	else echo "missing Debian packages: $$missing (run: sudo apt-get install $$missing)"; fi

# torch first, pinned to the CPU build on this disk; the package itself declares a range.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev,ray,docs]'
	touch $(STAMP)

run: install
	$(BIN)/mddpg train --algo multi --env Pendulum-v1 --agents 3

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy mddpg_cli

test: lint docs-build
	$(BIN)/pytest

# The site goes to build/site (git-ignored); --strict makes a broken link, image or anchor
# an error. NO_MKDOCS_2_WARNING silences the theme's banner about its end of life.
DOCS_ENV := NO_MKDOCS_2_WARNING=1

docs-build: install
	$(DOCS_ENV) $(BIN)/mkdocs build --strict --site-dir build/site

docs: install
	$(DOCS_ENV) $(BIN)/mkdocs serve

check-learning: install
	$(BIN)/mddpg study run experiments/learning.toml
	$(BIN)/mddpg study report experiments/learning.toml

# ddpg 256-256 on HalfCheetah-v5, 200k steps, 3 seeds, tuned on seed 100 (a study file).
check-halfcheetah: install
	$(BIN)/mddpg study tune experiments/halfcheetah_256.toml
	$(BIN)/mddpg study run experiments/halfcheetah_256.toml
	$(BIN)/mddpg study report experiments/halfcheetah_256.toml

check-bf16: install
	$(BIN)/mddpg study run experiments/bf16.toml
	$(BIN)/mddpg study report experiments/bf16.toml

# bf16 in the actor alone and in the critic alone, multi on HalfCheetah-v5 (about 1.5 h).
check-bf16-parts: install
	$(BIN)/mddpg study run experiments/bf16_parts.toml
	$(BIN)/mddpg study report experiments/bf16_parts.toml

# Every shipped study report regenerated into a temporary folder and compared with the
# shipped one (a stale report fails), and the tree checked unchanged by the reads.
check-reports: install
	$(BIN)/python experiments/check_reports.py

sample: install
	$(BIN)/python experiments/make_sample.py

# The paper's study, one file (experiments/paper/paper.toml): `tune` on seeds 100-102,
# `paper` runs (or resumes) every env's group, then writes the report and figures;
# STUDY_ARGS, e.g. "--envs Pendulum-v1", picks envs.
STUDY := experiments/paper/paper.toml

tune: install
	$(BIN)/mddpg study tune $(STUDY) $(STUDY_ARGS)

paper: install
	$(BIN)/mddpg study run $(STUDY) $(STUDY_ARGS)
	$(BIN)/mddpg study report $(STUDY)

paper-report: install
	$(BIN)/mddpg study report $(STUDY)

# multi on HalfCheetah with sigma adapted every 100 env steps, on tuning seeds 100-104.
paper-adapt: install
	$(BIN)/mddpg study run experiments/paper/adapt_every.toml
	$(BIN)/mddpg study report experiments/paper/adapt_every.toml

# BENCH_ARGS, e.g. "--repeats 1 --envs HalfCheetah-v5", goes to the single-run script and
# GRID_ARGS, e.g. "--timed 500 --envs Pendulum-v1", to the grid script (--help lists all).
# Each script writes its figures beside itself; bench_targets.py prints them against the
# speed targets at the end, with the CPU that measured them.
bench: bench-install
	$(BIN)/python experiments/bench_update.py
	$(BIN)/python experiments/bench_throughput.py --out experiments/bench_results.json $(BENCH_ARGS)
	$(BIN)/python experiments/bench_grid.py --envs Pendulum-v1,InvertedDoublePendulum-v5 \
		--out experiments/bench_grid_results_64.json $(GRID_ARGS)
	$(BIN)/python experiments/bench_threads.py
	$(BIN)/python experiments/bench_scale.py
	$(BIN)/python experiments/bench_startup.py
	$(BIN)/python experiments/bench_targets.py

# The paper study's groups trained on the eager and on the compiled update (about 15 min).
study-rates: install
	$(BIN)/python experiments/study_rates.py

bench-update: install
	$(BIN)/python experiments/bench_update.py

# bf16 products computed in fp32 (CPUs without bf16 kernels) against torch's bf16 kernels.
bench-bf16: install
	$(BIN)/python experiments/bench_bf16.py

# One pack of K = 3 ... 96 runs: env steps/s of the pack and per run, laps, % of matmul peak.
bench-scale: install
	$(BIN)/python experiments/bench_scale.py $(SCALE_ARGS)
	$(BIN)/python experiments/bench_startup.py

bench-grid: bench-install
	$(BIN)/python experiments/bench_grid.py $(GRID_ARGS)
	$(BIN)/python experiments/bench_threads.py

bench-install: install
	$(BIN)/python -m pip install --quiet -e '.[dev,ray,bench]'

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache build/site
