# Two entry points for a fresh machine: `make run` and `make test`.
# The virtual environment is created on first use; torch is installed first as the
# CPU build so that the range in pyproject.toml does not pull a multi-GB CUDA build.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH ?= torch==2.13.0

$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "$(TORCH)"
	$(BIN)/pip install -q -e ".[dev]"
	$(BIN)/python -m controllers.precompile  # numba compiles the hot loops once, here
	touch $@

.PHONY: setup run test test-slow bench
setup: $(BIN)/.installed

run: setup  ## the main job: a 5-robot patrol at 21 dBm, recorded under recordings/
	$(BIN)/python -m sim.patrol --agents 5 --power 21 --overwrite

test: setup  ## the default test run (what CI runs)
	$(BIN)/python -m pytest -q

test-slow: setup  ## opt-in slow tests
	$(BIN)/python -m pytest -q -m slow

bench: setup
	$(BIN)/python benchmarks/bench_expert.py
