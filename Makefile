# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
# Each creates .venv and installs what it needs on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint bench clean

# uv resolves and installs the same wheels as pip in about 17 s against pip's 70 s on the 2-core
# machine (18 Dec, a fresh venv, warm download caches); where uv cannot be installed, pip does it
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	( $(PY) -m pip install --quiet --disable-pip-version-check uv && \
	  $(PY) -m uv pip install --quiet --python $(PY) -e '.[test]' ) || \
	  $(PY) -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m jaxfusion demo

# pytest-xdist: one worker per core (JAX compiles on one thread, so a single process leaves
# the second core idle most of the time); --dist loadfile keeps a file's module fixtures on one
# worker, so each is built once; --no-loadscope-reorder keeps the order tests/conftest.py gives
# the files (longest first, from tests/file_seconds.json), so neither worker idles at the end
XDIST := -n $(or $(JOBS),2) --dist loadfile --no-loadscope-reorder

# the whole suite: lint, unit tests and the end-to-end runs (what CI runs)
test: $(STAMP) lint
	$(PY) -m pytest -q --durations=25 $(XDIST)

# the unit tests only (no tests/integration), for your own loop
test-fast: $(STAMP)
	$(PY) -m pytest -q $(XDIST) -m "not slow"

lint: $(STAMP)
	$(PY) -m ruff check .

bench: $(STAMP)
	$(PY) benchmarks/bench_update.py

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
