# The README's two commands: `make run` (the main job) and `make test` (the test suite).
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup run test lint bench clean

setup:
	bash scripts/setup.sh

run: setup
	$(PY) scripts/main_job.py

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy shared edge gcs sim bench tests
	$(VENV)/bin/lint-imports

test: lint
	$(PY) -m pytest -q tests

bench: setup
	$(PY) bench/transport.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
