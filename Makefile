# `make run` and `make test` work on a fresh clone: they create .venv if missing.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test test-long lint bench clean nemesis

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/antiflock run --seed 1 $(ARGS)

test: $(STAMP) lint
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# the checks that take minutes (the paper's figures, long fault runs, fuzzing, barrages, long
# safety simulations, 50 agent processes, the comms study's real-process subset): outside the 10-minute CI suite; about 15 minutes on 2 cores
test-long: $(STAMP)
	$(BIN)/python -m pytest -m long $(PYTEST_ARGS)

# the long seeded fault run (about 15 minutes), outside the default suite
nemesis: $(STAMP)
	$(BIN)/python -m pytest -m nemesis $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check antiflock_agents sim_world deploy tests bench
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python bench/bench_engine.py
	$(BIN)/python bench/bench_decision.py
	$(BIN)/python bench/bench_delta.py
	$(BIN)/python bench/bench_convergence.py
	$(BIN)/python bench/bench_transport.py
	$(BIN)/python bench/bench_distributed.py
	$(BIN)/python bench/bench_realtime.py
	$(BIN)/python bench/first_contact.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
