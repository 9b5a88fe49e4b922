# Every target creates .venv and installs what it needs when missing; all are idempotent.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
OUT    ?= out

.PHONY: venv test test-fast demo bench clean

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

test: venv
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest

test-fast: venv
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -m "not slow"

demo: venv
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/morph-gcs demo --out $(OUT)/demo

bench: venv
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/morph-gcs bench all --json $(OUT)/bench/bench.json --markdown $(OUT)/bench/bench.md --plots $(OUT)/bench
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/morph-gcs campaign quick --out $(OUT)/bench/campaign-quick

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
