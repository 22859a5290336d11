# SculptBot: `make demo` and `make test` set everything up on a fresh clone.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: setup demo test bench chaos clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/install-system-packages.sh scripts/install-cpu-torch.sh
	./scripts/install-system-packages.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	./scripts/install-cpu-torch.sh $(BIN)/pip
	$(BIN)/pip install -q -e '.[dev,cluster]'
	touch $(STAMP)

# One grasp observed end to end (and fusion re-executed against its recording), then the closed loop
# sculpting the line with the best learned planner of reports/sculpt (cem-rim, on the model launch/sim.yaml
# names), which stops by itself when no grasp is predicted to gain more than the observation noise; the
# episode also stops once 3 grasps in a row have not lowered the observed CD (--patience), or at 12 (the
# line is the target it shapes most visibly; the X stays a notched disc: README, "Planning and sculpting").
demo: setup
	$(BIN)/sculptbot demo
	$(BIN)/sculptbot sculpt --target line --launch launch/sim.yaml --planner cem-rim --max-grasps 12 --patience 3

test: setup
	$(BIN)/python -m pytest -q -ra

bench: setup
	$(BIN)/pip install -q -e '.[dev,cluster,bench]'   # dora-rs: the peer the bus is measured against
	$(BIN)/python -m benchmarks

# Kill -9 each service in turn during a sculpt, fuzz every input and queryable, damage recordings; the
# table goes to reports/chaos/README.md (and the README's Reliability section quotes it).
chaos: setup
	$(BIN)/sculptbot chaos --launch launch/sim.yaml --out reports/chaos

clean:
	rm -rf $(VENV) build *.egg-info
