# Two commands on a fresh machine:  `make demo`  and  `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# DDS stays on this machine (docs/ARCHITECTURE.md); tests pick their own ROS_DOMAIN_ID per process.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= 42

DEMO_BAG := bags/demo_mixed

.PHONY: venv demo test test-fast lint bench bags sim-demo gridworld gridworld-maps gridworld-phase gridworld-results repro repro-pixels estimators driving driving-judge camera coaching results inspect-results clean

# The dev/test environment includes the optional Ray, ONNX and d3rlpy extras (requirements-ray.txt,
# requirements-onnx.txt, requirements-d3rlpy.txt), so the tests cover nac-repro's parallel path,
# nac-export / policy_node's onnxruntime backend and the d3rlpy peers too; the package runs without them.
$(BIN)/.installed: requirements.txt requirements-ray.txt requirements-onnx.txt requirements-d3rlpy.txt requirements-dev.txt setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install -r requirements.txt -r requirements-ray.txt -r requirements-onnx.txt -r requirements-dev.txt
	$(BIN)/python -m pip install --no-deps -r requirements-d3rlpy.txt  # d3rlpy peers: see the file
	$(BIN)/python -m pip install --no-deps --no-build-isolation -e .
	touch $@

venv: $(BIN)/.installed

# The main job: NAC on the bundled mixed-quality demonstrations (state observations, quick preset):
# pretrain, fine-tune in the sim, evaluate against the demonstrations, plot. Replaces runs/demo.
demo: venv
	rm -rf runs/demo
	$(BIN)/nac-train --bag $(DEMO_BAG) --obs state --algo nac --preset quick --seed 0 --out runs/demo

# Regenerates the bundled bag (committed; ~2 MB): expert, 30 % and 50 % imperfect episodes in turn.
bags: venv
	rm -rf $(DEMO_BAG)
	$(BIN)/nac-demos --out $(DEMO_BAG) --corrupt 0,0.3,0.5 --time-limit 200 --transitions 3000 --seed 0

sim-demo: venv
	$(BIN)/nac-sim-demo --out runs/sim-demo

gridworld: venv
	$(BIN)/nac-gridworld --seeds 5 --out runs/gridworld

# Toy Minecraft on generated maps (docs/RESULTS.md (6)): 20 maps x 3 seeds, one setting; and the phase diagram
gridworld-maps: venv
	$(BIN)/nac-gridworld --generate 20 --seed 0 --seeds 3 --jobs 2 --out runs/gridworld-generated

gridworld-phase: venv
	$(BIN)/nac-gridworld --phase-diagram --default-map --map sim/maps/gen1000_000.txt sim/maps/gen1000_005.txt \
		--seeds 3 --gammas 0.5,0.6,0.7 --alpha-scales 0.5,1,2 --steps 2500,5000,10000 --jobs 2 --out runs/gridworld-phase

# Copies the three grid-world runs' figures and tables into docs/results/gridworld/ (committed).
gridworld-results: gridworld gridworld-maps gridworld-phase
	mkdir -p docs/results/gridworld
	cp runs/gridworld/gridworld.png docs/results/gridworld/default.png
	cp runs/gridworld/results.txt docs/results/gridworld/default.txt
	cp runs/gridworld-generated/gridworld.png docs/results/gridworld/generated.png
	cp runs/gridworld-generated/results.txt docs/results/gridworld/generated.txt
	cp runs/gridworld-phase/phase.png runs/gridworld-phase/phase.txt docs/results/gridworld/

# The paper's experiments (docs/RESULTS.md): the whole grid on state observations (~1 h on 2 cores),
# and the camera at scaled budgets for 30 % imperfect demonstrations. Rerunning resumes cell by cell.
REPRO_SEEDS ?= 5
repro: venv
	$(BIN)/nac-repro --preset quick --seeds $(REPRO_SEEDS) --out runs/repro-quick

# The estimator study (docs/LEARNING.md): NAC's V̂ / target / scale variants after the demonstrations,
# held-out demonstrations (seed 1) and seeds (100-102); how nac_ros's NAC defaults were chosen.
estimators: venv
	$(BIN)/nac-repro --preset quick --experiments estimators --out runs/estimators

# The driving study (docs/LEARNING.md): hours of cells; each finished one is kept in docs/results/driving/cells
# (commit them), so the same command continues on another machine. Then the held-out judgement.
driving: venv
	$(BIN)/nac-repro --preset quick --experiments driving --keep docs/results/driving --out runs/driving

# The camera study (docs/LEARNING.md): the pixels preset's encoder, on the driving study's choice bags as frames
camera: venv
	$(BIN)/nac-repro --preset quick --experiments camera --keep docs/results/camera --out runs/camera

# The coaching study (nac_ros/experiments/coaching_study.py): chains of recordings and runs, kept in docs/results/coaching
coaching: venv
	$(BIN)/nac-repro --experiments coaching --keep docs/results/coaching --out runs/coaching

# The driving study's judgement (docs/LEARNING.md, "Judgement"): 120 cells on held-out bags and seeds, one of
# them recorded through the browser cockpit (needs chromium); ~6 h of the 2 cores, kept in docs/results/driving-judge
driving-judge: venv
	$(BIN)/nac-repro --preset quick --experiments driving_judge --keep docs/results/driving-judge --out runs/driving-judge

repro-pixels: venv
	$(BIN)/nac-repro --preset pixels --out runs/repro-pixels --experiments imperfect --conditions 30% \
		--methods nac,dqfd,bc

# Copies the reports' tables and figures into docs/results/ (committed; docs/RESULTS.md discusses them).
results:
	for p in quick pixels; do rm -rf docs/results/$$p; mkdir -p docs/results/$$p; \
		cp runs/repro-$$p/report/*.md runs/repro-$$p/report/*.png runs/repro-$$p/report/*.json docs/results/$$p/; done

# nac-inspect against the demonstrator's marked mistakes (30 % / 50 % bags; AUROC, precision) and BC / NAC
# trained on the cleaned vs the raw bags; table + PNG in docs/results/inspect/ (committed). Resumes run by run.
INSPECT_SEEDS ?= 5
inspect-results: venv
	nice -n 10 $(BIN)/nac-inspect --measure docs/results/inspect --seeds $(INSPECT_SEEDS) --work runs/inspect-results

# The whole suite, lint first (ruff.toml): what CI runs.
test: venv lint
	$(BIN)/python -m pytest -q test

lint: venv
	$(BIN)/ruff check .

# The edit-test loop: lint, then every test that needs no live ROS graph, browser or long training
# (markers in setup.cfg, found by test/conftest.py), on every core. make test stays the whole suite.
test-fast: venv lint
	$(BIN)/python -m pytest -q -n auto --dist loadgroup -m "not graph and not browser and not slow" test

bench: venv
	for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf build install log runs
