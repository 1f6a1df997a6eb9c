# The README's two commands: `make run` (the main job) and `make test` (the test suite).
VENV ?= .venv
PY := $(VENV)/bin/python
# djitellopy (a standard Tello client) needs opencv-python, which would clobber our
# opencv-python-headless: it gets its own environment, used only by one interoperability test.
DJT_VENV ?= .venv-djitellopy
DJT := $(DJT_VENV)/bin/python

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

$(DJT):
	python3 -m venv $(DJT_VENV)
	$(DJT_VENV)/bin/python -m pip install -q "djitellopy==2.5.0"

test: lint $(DJT)
	MAVNAV_DJITELLOPY_PYTHON=$(CURDIR)/$(DJT) $(PY) -m pytest -q tests

bench: setup
	$(PY) bench/transport.py

clean:
	rm -rf $(VENV) $(DJT_VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
