# Two-command quickstart: `make demo` (set up + run the main job) and `make test` (set up + run the tests).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
SHARED ?= $(abspath ../shared)
# Optional extras installed by `make setup` (CI adds realsense so the SDK playback tests run).
EXTRAS ?= dev,tensorboard

.PHONY: setup demo test test-fast test-parallel lint soak bench clean

$(BIN)/maqp: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# CPU build of torch; an unpinned torch would pull a multi-GB CUDA build.
	$(BIN)/pip install -q "torch==2.13.0" || $(BIN)/pip install -q torch
	$(BIN)/pip install -q -e ".[$(EXTRAS)]"
	touch $(BIN)/maqp

setup: $(BIN)/maqp

# The main job on the built-in default: a bundled zoo network + its bundled HDPOS patch on synthetic scenes (offline).
demo: setup
	$(BIN)/maqp demo --out runs/demo
	@echo "demo: report in runs/demo/index.html (index.md, fig_patch.png, fig_quality.png, summary.json)"

test: setup
	MAQP_SHARED=$${MAQP_SHARED:-$(SHARED)} $(BIN)/python -m pytest -q

# The fast tier: every test not marked slow (a marker, or tests/slow_tests.txt; how it was measured is noted there).
test-fast: setup
	MAQP_SHARED=$${MAQP_SHARED:-$(SHARED)} $(BIN)/python -m pytest -q -m "not slow"

# Everything, in parallel (pytest-xdist from the dev extras): N=2 workers by default, N=auto for one per core.
N ?= 2
test-parallel: setup
	MAQP_SHARED=$${MAQP_SHARED:-$(SHARED)} $(BIN)/python -m pytest -q -n $(N)

# ruff over src/ (configuration in pyproject.toml)
lint: setup
	$(BIN)/ruff check src

# Long safety checks, run locally (not in CI): 10,000 random cases of the hand-invariant property test and a long
# stream soak (resident memory, p50/p99 latency).
soak: setup
	MAQP_INVARIANT_EXAMPLES=$${MAQP_INVARIANT_EXAMPLES:-10000} MAQP_SOAK_FRAMES=$${MAQP_SOAK_FRAMES:-10000} \
	  $(BIN)/python -m pytest -q -p no:cacheprovider tests/safety/test_hand_invariant.py tests/safety/test_soak.py

bench: setup
	$(BIN)/python benchmarks/bench_models.py

clean:
	rm -rf $(VENV) runs build *.egg-info
