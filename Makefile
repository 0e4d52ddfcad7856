# make demo / make test create .venv on first use and install the project into it (editable).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= out/demo

.PHONY: demo test lint bench clean mc faults validate fuzz soak data results

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/companion experiment paper --out $(DEMO_OUT)/no_vision --no-vision
	$(BIN)/companion experiment paper --out $(DEMO_OUT)/vision
	@echo
	@echo "Figures: $(DEMO_OUT)/no_vision/fig6.png  $(DEMO_OUT)/vision/fig7.png"
	@echo "Metrics: $(DEMO_OUT)/no_vision/metrics.json  $(DEMO_OUT)/vision/metrics.json"
	@echo
	$(BIN)/python -m companion.analysis.demo --out $(DEMO_OUT)/live

# Two xdist workers: tests marked `live` (real-time processes) form one group that one worker runs one at a time,
# while the other worker runs everything in-process; MAVProxy's own venv is installed meanwhile (tests/conftest.py).
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup --prewarm-mavproxy -m "not slow" $(PYTEST_ARGS)

# The 50 runs on two local worker processes (Dask); MC_ARGS="--jobs 1" runs them here, "--cluster tcp://HOST:8786"
# on a cluster.
MC_ARGS ?= --jobs 2
mc: $(STAMP)
	$(BIN)/companion experiment paper --out out/mc50 --runs 50 $(MC_ARGS)

# The real recordings the validations and data tests use, downloaded from their public originals into the user
# cache (checked by SHA-256); `companion data where` tells where each is found. DATA_ARGS="--mirror URL" etc.
data: $(STAMP)
	$(BIN)/companion data fetch $(DATA_ARGS)

validate: $(STAMP)
	$(BIN)/companion validate rtk --out out/validate/rtk
	$(BIN)/companion validate euroc --out out/validate/euroc --runs 10

# The measured tables of docs/results.md (those between <!-- results:NAME --> markers) rewritten from fresh runs of
# both validations and the real DataFlash replay (bench/results.py; RESULTS_ARGS="--from out/results" reuses them).
results: $(STAMP)
	$(BIN)/python bench/results.py $(RESULTS_ARGS)

FUZZ_N ?= 1000000
fuzz: $(STAMP)
	for t in mavlink tracks config; do $(BIN)/python fuzz/run.py --target $$t --n $(FUZZ_N) || exit 1; done

faults: $(STAMP)
	$(BIN)/python -m sitl.campaign --out out/faults

# One simulated hour at 400 Hz IMU with vision through the live chain (bench/soak.py); prints the table, exit 1 on
# a failed check. E.g. SOAK_ARGS="--speedup 4 --link tcp" on a loaded machine.
SOAK_ARGS ?= --speedup 8 --link udp
soak: $(STAMP)
	$(BIN)/python bench/soak.py --minutes 60 --imu-rate 400 --out out/soak $(SOAK_ARGS)

bench: $(STAMP)
	$(BIN)/python bench/suite.py $(BENCH_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) out .pytest_cache
