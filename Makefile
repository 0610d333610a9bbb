# Every target creates .venv and installs the pinned set on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
ARGS ?=

.PHONY: install test train lint bench bench-update bench-memory swiss-roll clean

# catsac_jax/__init__.py too: an editable install made before it existed would not run it.
$(STAMP): pyproject.toml requirements.lock catsac_jax/__init__.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c requirements.lock -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

train: $(STAMP)
	$(PY) -m catsac_jax.train env=ant $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check catsac_jax tests experiments

bench: $(STAMP)
	$(PY) experiments/bench.py $(ARGS)

bench-update: $(STAMP)
	$(PY) experiments/bench_update.py $(ARGS)

bench-memory: $(STAMP)
	$(PY) experiments/memory.py $(ARGS)

swiss-roll: $(STAMP)
	$(PY) experiments/swiss_roll.py $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache
