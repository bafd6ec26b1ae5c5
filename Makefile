# Two commands on a fresh machine:  `make demo`  and  `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# DDS stays on this machine (docs/ARCHITECTURE.md); tests pick their own ROS_DOMAIN_ID per process.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= 42

DEMO_BAG := bags/demo_mixed

.PHONY: venv demo test bench bags sim-demo gridworld repro repro-pixels results clean

# The dev/test environment includes the optional Ray extra (requirements-ray.txt), so the tests cover
# nac-repro's parallel path too; the package itself runs without it.
$(BIN)/.installed: requirements.txt requirements-ray.txt setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install -r requirements.txt -r requirements-ray.txt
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

# The paper's experiments (docs/RESULTS.md): the whole grid on state observations (~1 h on 2 cores),
# and the camera at scaled budgets for 30 % imperfect demonstrations. Rerunning resumes cell by cell.
REPRO_SEEDS ?= 5
repro: venv
	$(BIN)/nac-repro --preset quick --seeds $(REPRO_SEEDS) --out runs/repro-quick

repro-pixels: venv
	$(BIN)/nac-repro --preset pixels --out runs/repro-pixels --experiments imperfect --conditions 30% \
		--methods nac,dqfd,bc

# Copies the reports' tables and figures into docs/results/ (committed; docs/RESULTS.md discusses them).
results:
	for p in quick pixels; do rm -rf docs/results/$$p; mkdir -p docs/results/$$p; \
		cp runs/repro-$$p/report/*.md runs/repro-$$p/report/*.png runs/repro-$$p/report/*.json docs/results/$$p/; done

test: venv
	$(BIN)/python -m pytest -q test

bench: venv
	for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf build install log runs
