# Every target sets up .venv first (scripts/bootstrap.sh: quick when nothing changed).
SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV := .venv
BIN := $(VENV)/bin
DEMO := out/demo
LINT_PATHS := shared services tests benchmarks
TYPE_PATHS := shared services

.PHONY: help bootstrap demo plan test lint format bench clean

help:
	@echo "make demo       the main job: the whole system in simulation, a run report in $(DEMO)/"
	@echo "make plan       the planner alone: out/plan/plan.json and plan.png for step:angle=20"
	@echo "make test       ruff, mypy and the test suite"
	@echo "make lint       ruff check, ruff format --check and mypy"
	@echo "make format     ruff format"
	@echo "make bench      run every benchmarks/bench_*.py"
	@echo "make bootstrap  set up .venv (done by every target)"
	@echo "make clean      remove out/ and the tool caches (not .venv)"

bootstrap:
	@scripts/bootstrap.sh

demo: bootstrap
	$(BIN)/flipper demo --scenario step:angle=20 --out $(DEMO)

plan: bootstrap
	@mkdir -p out/plan
	$(BIN)/flipper plan step:angle=20 --start 0 0 --goal 1.5 0 \
		--out out/plan/plan.json --figure out/plan/plan.png

# The suite runs in two phases: everything but the real-time system tests on both cores,
# then the real-time tests (seven service processes in a 100 Hz loop each) one after another
# on an otherwise idle machine, so a planner test on the other core cannot starve them.
# Both phases always run; the target fails if either does.
test: bootstrap
	@scripts/system_deps.sh
	$(BIN)/ruff check $(LINT_PATHS) && $(BIN)/mypy $(TYPE_PATHS)
	@status=0; \
	$(BIN)/pytest -q -n 2 --dist loadgroup -m "not realtime" || status=1; \
	$(BIN)/pytest -q -m realtime || status=1; \
	if [ $$status -ne 0 ]; then echo "make test: FAILED (see above)" >&2; fi; \
	exit $$status

lint: bootstrap
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/ruff format --check $(LINT_PATHS)
	$(BIN)/mypy $(TYPE_PATHS)

format: bootstrap
	$(BIN)/ruff format $(LINT_PATHS)

bench: bootstrap
	@set -e; for f in benchmarks/bench_*.py; do \
		echo "== $$f"; $(BIN)/python "$$f"; \
	done

clean:
	rm -rf out .pytest_cache .mypy_cache .ruff_cache
