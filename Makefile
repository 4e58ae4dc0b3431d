# The README's two commands: `make demo` (the main job) and `make test` (the test suite).
PY ?= python3

.PHONY: install demo test bench
install:
	$(PY) -m pip install -q -e '.[dev]'

demo: install
	$(PY) -m dorl_runtime demo

test: install
	$(PY) -m pytest -q

bench: install
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done
