# Two commands on a fresh machine:  `make demo`  and  `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# DDS stays on this machine (shared/DESIGN.md); tests pick their own ROS_DOMAIN_ID per process.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= 42

DEMO_BAG := bags/demo_mixed

.PHONY: venv demo test bench bags sim-demo gridworld clean

$(BIN)/.installed: requirements.txt setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install -r requirements.txt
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

test: venv
	$(BIN)/python -m pytest -q test

bench: venv
	for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf build install log runs
