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

.PHONY: setup setup-browser run test lint bench bench-gpu bench-console clean

setup:
	TORCH=$(TORCH) bash scripts/setup.sh

run: setup
	$(PY) -m gcs demo

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy shared edge gcs sim bench analysis tests
	$(VENV)/bin/lint-imports

$(DJT):
	python3 -m venv $(DJT_VENV)
	$(DJT_VENV)/bin/python -m pip install -q "djitellopy==2.5.0"

# Debian's Chromium and chromedriver for the console's browser tests (apt-get when missing).
setup-browser:
	bash scripts/setup-browser.sh

test: lint $(DJT) setup-browser
	MAVNAV_DJITELLOPY_PYTHON=$(CURDIR)/$(DJT) $(PY) -m pytest -q tests

bench: setup
	$(PY) bench/transport.py

# Depth, pilot and PPO-update timings on the GPU when there is one (CPU rows always); needs only
# torch and numpy besides the repository, so a GPU machine with its own torch can run it as is.
bench-gpu: setup
	$(PY) bench/gpu.py

# The console in a real headless Chromium: camera latency in the page, the console's CPU.
bench-console: setup setup-browser
	$(PY) bench/console.py

clean:
	rm -rf $(VENV) $(DJT_VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache

# ---------------------------------------------------------------- the reproduction (docs/results.md)
POLICY ?= models/policy/dppo.pt
# Processes flying eval cells side by side (same records as 1; one per core).
JOBS ?= 2
ARENAS := --arena hallway --arena testbed:low --arena testbed:medium --arena testbed:high --arena warehouse
EVAL := $(PY) -m gcs eval --jobs $(JOBS) --runs 10 --cap-m 5000 --seed 0 $(ARENAS)

.PHONY: results select-checkpoint eval-sim-truth eval-student eval-both-ways eval-rc eval-reflex eval-sitl dagger main-job-starts table1 bench-all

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

# The embedded student depth network in the loop (the pilot's real input), on the pilot's own path:
# the 320x240 render through the camera JPEG (q85) and the student, then the view; 20 runs, 500 m
# cap, three arenas, paired with simulator depth on the same seeds and cap (same paths until the
# first difference in view). STUDENT_POLICIES adds policies to compare (e.g. the previous one).
STUDENT_POLICIES ?=
STUDENT_ARENAS := --arena hallway --arena testbed:medium --arena warehouse
eval-student: setup
	OMP_NUM_THREADS=1 $(PY) -m gcs eval --jobs $(JOBS) --runs 20 --cap-m 500 --seed 0 $(STUDENT_ARENAS) \
	  --policy $(POLICY) $(foreach p,$(STUDENT_POLICIES),--policy $(p)) --policy heuristic --depth student \
	  --depth-engine onnxruntime --out docs/results/eval-student
	OMP_NUM_THREADS=1 $(PY) -m gcs eval --jobs $(JOBS) --runs 20 --cap-m 500 --seed 0 $(STUDENT_ARENAS) \
	  --policy $(POLICY) $(foreach p,$(STUDENT_POLICIES),--policy $(p)) --depth sim-truth \
	  --out docs/results/eval-student-pair

# The hallway with the student, each start pose flown both ways round the loop (the second time
# turned 180 degrees): does any run collide within its first 50 m?
eval-both-ways: setup
	OMP_NUM_THREADS=1 $(PY) -m gcs eval --jobs $(JOBS) --runs 20 --cap-m 50 --seed 0 --arena hallway \
	  --policy $(POLICY) --depth student --depth-engine onnxruntime --out docs/results/eval-both-ways/ahead
	OMP_NUM_THREADS=1 $(PY) -m gcs eval --jobs $(JOBS) --runs 20 --cap-m 50 --seed 0 --arena hallway \
	  --policy $(POLICY) --depth student --depth-engine onnxruntime --start-yaw-offset 180 \
	  --out docs/results/eval-both-ways/turned

# rc mode (velocities held for one control period, with the vehicle's lags) on the student's depth,
# against the free-space heuristic on the same depth: 20 runs (the issue's minimum), 100 m cap (for
# time: rc mode integrates the vehicle model and renders every period; about 6.5 min with 2 jobs on
# an idle 2-core machine).
eval-rc: setup
	OMP_NUM_THREADS=1 $(PY) -m gcs eval --jobs $(JOBS) --runs 20 --cap-m 100 --seed 0 $(STUDENT_ARENAS) \
	  --policy $(POLICY) --policy heuristic --depth student --depth-engine onnxruntime --mode rc \
	  --out docs/results/eval-rc-20

# The pilot with its reflex (gcs fly --reflex: the metric student, the reflex's own settings; e.g.
# REFLEX_FLAGS="--reflex-guard-m 1.0" flies session 14's), on the held-out arenas as eval-student,
# eval-both-ways and eval-rc fly the pilot without it (docs/results/reflex2/SELECTION.md chose the
# guard on tuning layouts). Results in REFLEX_OUT.
REFLEX_FLAGS ?=
REFLEX_OUT ?= docs/results/reflex3
REFLEX := --reflex $(REFLEX_FLAGS) --depth student --depth-engine onnxruntime
eval-reflex: setup
	OMP_NUM_THREADS=1 $(PY) -m gcs eval --jobs $(JOBS) --runs 20 --cap-m 500 --seed 0 $(STUDENT_ARENAS) \
	  --policy $(POLICY) $(REFLEX) --out $(REFLEX_OUT)/eval-student
	OMP_NUM_THREADS=1 $(PY) -m gcs eval --jobs $(JOBS) --runs 20 --cap-m 50 --seed 0 --arena hallway \
	  --policy $(POLICY) $(REFLEX) --start-yaw-offset 180 --out $(REFLEX_OUT)/eval-both-ways-turned
	OMP_NUM_THREADS=1 $(PY) -m gcs eval --jobs $(JOBS) --runs 20 --cap-m 100 --seed 0 $(STUDENT_ARENAS) \
	  --policy $(POLICY) --policy heuristic $(REFLEX) --mode rc --out $(REFLEX_OUT)/eval-rc

# Software in the loop: sim --tello -> edge -> gcs fly, real processes in real time, 5 runs per
# arena at a 50 m cap, beside the in-process student evaluation of the same start poses.
eval-sitl: setup
	OMP_NUM_THREADS=1 $(PY) -m gcs eval-sitl --policy $(POLICY) --arena hallway --arena testbed:medium \
	  --runs 5 --cap-m 50 --compare --out docs/results/eval-sitl

# DAgger: the shipped policy (simulator depth) teaches a copy of itself that sees the student's
# depth on the pilot's path (docs/results.md, "Flying on estimated depth").
dagger: setup
	OMP_NUM_THREADS=1 $(PY) -m gcs dagger --out runs/dagger-a

# The main job from its default start (held-out run 0) and five others.
main-job-starts: setup
	for i in 0 1 2 3 4 5; do $(PY) -m gcs demo --start-index $$i --out runs/main_job/start-$$i || exit 1; done

# Table I in spirit: depth view vs RGB view, same config, per seed pair (seed 0: 184k steps each;
# seed 1: 80k steps each, side by side at low priority; seed 2: 120k each, side by side). The training logs are committed under models/policy.
table1: setup
	$(PY) -m analysis.table1 --depth models/policy --rgb models/policy/rgb-run \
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
