# Every target creates .venv and installs what it needs when missing; all are idempotent.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
OUT    ?= out

.PHONY: venv test test-fast lint demo bench clean

venv: $(STAMP)

# torch first, pinned: pip then takes the CPU wheel on disk instead of
# resolving a newer CUDA build through another requirement.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[test]'
	# compile the numba kernels into their cache now, so the first flight loads instead of compiling
	OPENBLAS_NUM_THREADS=1 $(PY) -m gcs_tools.warm
	touch $(STAMP)

# Test processes mostly wait on the plant, autopilot and learner processes they start: more workers
# than cores keeps both cores busy (docs/development.md, "Parallel tests"). JOBS=0 runs in one process.
JOBS ?= 3
XDIST = $(if $(filter 0,$(JOBS)),-p no:xdist,-n $(JOBS) --dist worksteal)

test: venv
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest $(XDIST)

test-fast: venv
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest $(XDIST) -m "not slow"

lint: venv
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

demo: venv
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/morph-gcs demo --out $(OUT)/demo

bench: venv
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/morph-gcs bench all --json $(OUT)/bench/bench.json --markdown $(OUT)/bench/bench.md --plots $(OUT)/bench
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/morph-gcs campaign quick --out $(OUT)/bench/campaign-quick

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
