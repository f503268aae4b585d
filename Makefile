# The project's checks: `make test` is what CI runs (after installing with .ci/run).
PY ?= python

.PHONY: test lint typecheck unit bench

test: lint typecheck unit

lint:
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

typecheck:
	$(PY) -m mypy

unit:
	$(PY) -m pytest -q

bench:
	$(PY) benchmarks/bench_ik.py
