# Two entry points; each sets up .venv the first time (scripts/setup).
PY := .venv/bin/python

.PHONY: setup run test test-all lint bench

setup:
	@./scripts/setup

run: setup  ## the main job on the built-in synthetic humans
	$(PY) -m psp.anatomy report

test: setup  ## the default (fast) test suite; what CI runs
	$(PY) -m pytest -q

test-all: setup  ## including slow learning tests
	$(PY) -m pytest -q -m ''

lint: setup
	$(PY) -m ruff check psp tests

bench: setup
	$(PY) -m psp.bench sim
