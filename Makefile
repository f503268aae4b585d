# The project's checks: `make test` is what CI runs (after installing with .ci/run).
PY ?= python

.PHONY: test lint typecheck unit bench doctest doctest-slow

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

# every documented command (README.md, docs/, examples/README.md, --help); part of `unit` too
doctest:
	$(PY) -m pytest -q tests/test_docs_commands.py

# the same with the blocks marked slow run too (the full wing scans of docs/compare.md, ...)
doctest-slow:
	ARACMM_DOCTEST_SLOW=1 $(PY) -m pytest -q tests/test_docs_commands.py
