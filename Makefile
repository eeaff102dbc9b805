# dcc-ros: the two commands are `make demo` and `make test`; both bootstrap the workspace first.
VENV   ?= .venv
PY     := $(VENV)/bin/python
PYTEST_ARGS ?=

.PHONY: setup test test-fast demo lint bench clean

setup:
	@bash scripts/setup.sh

test: setup
	@$(PY) -m pytest -q $(PYTEST_ARGS)

# Everything but the slow tests (fresh-clone setup, long swarms), for quick iteration.
test-fast: setup
	@$(PY) -m pytest -q -m "not slow" $(PYTEST_ARGS)

demo: setup
	@bash scripts/demo.sh

lint: setup
	@$(VENV)/bin/ruff check dcc_core dcc_ros scripts tests

bench: setup
	@$(PY) scripts/bench_world.py
	@$(PY) scripts/bench_model.py
	@$(PY) scripts/bench_swarm.py

clean:
	rm -rf build install log .pytest_cache .ruff_cache
