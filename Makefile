# Two commands do all the set-up: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Reinstall only when pyproject.toml changes.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[tf,dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m vot_jax.demo

lint: $(STAMP)
	$(BIN)/ruff check .

# One pytest worker per core: a serial run keeps about 1.4 of 2 cores busy (README, make test).
TEST_WORKERS ?= 2

test: lint
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist worksteal

test-slow: lint
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist worksteal -m ''

# Every benchmark at its defaults; each prints what it measured (see bench/RESULTS.md).
bench: $(STAMP)
	for script in $(filter-out bench/machine.py,$(wildcard bench/*.py)); do $(BIN)/python $$script || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
