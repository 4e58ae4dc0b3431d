# The README's two commands: `make demo` (the main job) and `make test` (the test suite).
# Both install the project into a virtual environment of the checkout (.venv) on first use, so they
# work where the system interpreter refuses `pip install` (PEP 668, stock Debian/Ubuntu Python).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo test bench
install: $(STAMP)

# Reinstalled when pyproject.toml changes (the dependencies live there).
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || { \
	  echo "make: could not create $(VENV) with '$(PYTHON) -m venv'; on Debian/Ubuntu install python3-venv" >&2; \
	  rm -rf $(VENV); exit 1; }
	@echo "make: installing dorl-runtime and its test tools into $(VENV) (the first time takes several minutes: torch is ~5 GB)"
	$(PY) -m pip install -q --disable-pip-version-check -e '.[dev]'
	@touch $@

demo: install
	$(PY) -m dorl_runtime demo

# One pytest-xdist worker per core; tests/conftest.py keeps the real swarms on one worker, one after
# another (`make test TEST_WORKERS=0` runs everything in one process).
TEST_WORKERS ?= auto
test: install
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

bench: install
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done
