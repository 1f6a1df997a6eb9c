# The README's two commands: `make run` (the main job) and `make test` (the test suite).
VENV ?= .venv
PY := $(VENV)/bin/python
# djitellopy (a standard Tello client) needs opencv-python, which would clobber our
# opencv-python-headless: it gets its own environment, used only by one interoperability test.
DJT_VENV ?= .venv-djitellopy
DJT := $(DJT_VENV)/bin/python

# The torch build: cpu (the pinned CPU wheel, download-light) or cuda (`make setup TORCH=cuda`:
# the registry's default Linux wheel, the CUDA build; docs/deployment.md, "GCS with a GPU").
TORCH ?= cpu

.PHONY: setup run test lint bench bench-gpu clean

setup:
	TORCH=$(TORCH) bash scripts/setup.sh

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

# Depth, pilot and PPO-update timings on the GPU when there is one (CPU rows always); needs only
# torch and numpy besides the repository, so a GPU machine with its own torch can run it as is.
bench-gpu: setup
	$(PY) bench/gpu.py

clean:
	rm -rf $(VENV) $(DJT_VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache

# ---------------------------------------------------------------- the reproduction (docs/results.md)
POLICY ?= models/policy/dppo.pt
# Processes flying eval cells side by side (same records as 1; one per core).
JOBS ?= 2
ARENAS := --arena hallway --arena testbed:low --arena testbed:medium --arena testbed:high --arena warehouse
EVAL := $(PY) -m gcs eval --jobs $(JOBS) --runs 10 --cap-m 5000 --seed 0 $(ARENAS)

.PHONY: results select-checkpoint eval-sim-truth eval-student eval-rc table1 bench-all

# Model selection on validation arenas, never on the held-out ones: fresh procedural `meta`
# layouts (seeds 1000+, training draws its own), 40 runs, 1000 m cap, simulator depth. Pass the
# checkpoints to compare, e.g. make select-checkpoint CKPTS="models/policy/dppo.pt runs/x/step_*.zip"
# VAL_ENV sets the generator, e.g. VAL_ENV='{"meta": {"corridor_p": 0.4}}' VAL_OUT=docs/results/val-corridors
# (the rooms-and-corridors validation of the stage-2 fine-tune).
CKPTS ?= $(POLICY)
VAL_OUT ?= docs/results/val-meta
select-checkpoint: setup
	OMP_NUM_THREADS=1 $(PY) -m gcs eval --jobs $(JOBS) --runs 40 --cap-m 1000 --seed 1000 --arena meta --depth sim-truth \
	  $(if $(VAL_ENV),--env-kwargs '$(VAL_ENV)') $(foreach c,$(CKPTS),--policy $(c)) --no-plots --out $(VAL_OUT)

# MSF of the shipped policy and the baselines, simulator depth, step mode (10 runs, 5000 m cap).
eval-sim-truth: setup
	OMP_NUM_THREADS=1 $(EVAL) --policy $(POLICY) --policy random --policy straight --policy heuristic \
	  --depth sim-truth --training-log models/policy --out docs/results/eval-sim-truth

# The embedded student depth network in the loop (the pilot's real input): the RGB render goes
# through the student, then the view. Rendering RGB costs 7-26 ms a frame on this CPU, so this
# table uses a 500 m cap, 160x120 frames and three arenas; compare it with the sim-truth runs
# capped at 500 m (the same seeds fly the same path until the cap).
eval-student: setup
	OMP_NUM_THREADS=1 $(PY) -m gcs eval --jobs $(JOBS) --runs 10 --cap-m 500 --seed 0 --arena hallway --arena testbed:medium \
	  --arena warehouse --policy $(POLICY) --policy heuristic --depth student --depth-engine onnxruntime \
	  --frame-size 160x120 --out docs/results/eval-student

# rc mode (velocities held for one control period, with the vehicle's lags); the same 500 m cap
# and arenas as the student table, for time.
eval-rc: setup
	OMP_NUM_THREADS=1 $(PY) -m gcs eval --jobs $(JOBS) --runs 10 --cap-m 500 --seed 0 --arena hallway --arena testbed:medium \
	  --arena warehouse --policy $(POLICY) --policy heuristic --depth sim-truth --mode rc \
	  --out docs/results/eval-rc

# Table I in spirit: depth view vs RGB view, same config, per seed pair (seed 0: 184k steps each;
# seed 1: 80k steps each, side by side at low priority; seed 2: 120k each, side by side). The training logs are committed under models/policy.
table1: setup
	$(PY) bench/table1.py --depth models/policy --rgb models/policy/rgb-run \
	  --depth models/policy/table1-s1/depth --rgb models/policy/table1-s1/rgb \
	  --depth models/policy/table1-s2/depth --rgb models/policy/table1-s2/rgb \
	  --threshold 1000 --window 100 --max-steps 184320 --out docs/img/table1-return.png --json docs/results/table1.json

bench-all: setup
	$(PY) bench/transport.py
	$(PY) bench/simulator.py
	$(PY) bench/depth.py
	$(PY) bench/pilot.py
	$(PY) bench/train.py
	$(PY) bench/edge.py
