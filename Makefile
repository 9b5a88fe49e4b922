# Every target creates .venv and installs what it needs when missing; all are idempotent.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
OUT    ?= out
RESULTS := docs/results

.PHONY: venv test test-fast lint demo bench docs docs-serve clean

venv: $(STAMP)

# torch first, pinned: pip then takes the CPU wheel on disk instead of
# resolving a newer CUDA build through another requirement.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[test,docs]'
	# compile the numba kernels into their cache now, so the first flight loads instead of compiling
	OPENBLAS_NUM_THREADS=1 $(PY) -m gcs_tools.warm
	touch $(STAMP)

# Test processes mostly wait on the plant, autopilot and learner processes they start: more workers
# than cores keeps both cores busy (docs/development.md, "Parallel tests"). JOBS=0 runs in one process.
JOBS ?= 4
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

# Then the dated tables and plots into docs/results/ (the site's result files) and its index regenerated.
bench: venv
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/morph-gcs bench all --json $(OUT)/bench/bench.json --markdown $(OUT)/bench/bench.md --plots $(OUT)/bench
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/morph-gcs campaign quick --out $(OUT)/bench/campaign-quick
	mkdir -p $(RESULTS)/bench $(RESULTS)/campaign-quick
	cp $(OUT)/bench/bench.md $(OUT)/bench/*.png $(RESULTS)/bench/
	cp $(OUT)/bench/campaign-quick/report.md $(OUT)/bench/campaign-quick/*.png $(RESULTS)/campaign-quick/
	$(PY) -m gcs_tools.docgen --write

# the site into site/; --strict fails on any warning (a broken link, a page missing from the nav)
docs: venv
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir site

docs-serve: venv
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs serve

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache site
