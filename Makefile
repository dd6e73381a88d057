# Set-up commands. `make test` and `make demo` install what they need first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

# The test tiers (README, *Testing*; markers registered in pyproject.toml): a test marked
# realtime, subprocess, cluster or browser runs serially after the rest, because wall time, a
# real process, a Dask cluster or a real browser is its point and two of them at once would
# race for the cores;
# everything else runs on JOBS workers, a file to a worker (--dist loadfile: a file's
# module-scoped fixtures, e.g. one lock-step run read by many tests, are built once).
# An unmarked test is the fast tier: tests/conftest.py fails one over 2 CPU-s.
# ARGS: more pytest options, e.g. make test ARGS="--durations=50 --cpu-report=40"
ARGS     ?=
PYTEST   = $(BLAS_ONE) $(BIN)/python -m pytest $(ARGS)
JOBS     ?= 2
PARALLEL := -n $(JOBS) --dist loadfile
SERIAL   := realtime or subprocess or cluster or browser
# One BLAS thread a test process: the xdist workers fill the cores already, and OpenBLAS's
# own threads on the calibrations' small products only spin (2 CPU-s a wall second on the
# station and full-attitude fits, no faster).  Set in the environment to override.
BLAS_ONE := OPENBLAS_NUM_THREADS=$${OPENBLAS_NUM_THREADS:-1} OMP_NUM_THREADS=$${OMP_NUM_THREADS:-1}

.PHONY: install demo test check lint snapshots bench paper nightly clean

install: $(STAMP)

# setup.py builds the compiled kernels (Cython, bench/calibration/_kernels.pxi): an edit to
# them reinstalls, which rebuilds them in place.
KERNELS := setup.py bench/calibration/_kernels.pxi $(wildcard bench/calibration/_kernels_*.pyx)

$(STAMP): pyproject.toml $(KERNELS)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: install
	$(BIN)/magbench demo

lint: install
	$(BIN)/ruff check .
	$(BIN)/lint-imports

# Everything (what CI and the README run): the parallel part, then the serial part, which
# runs even if the first failed (one run shows every failure); fails if either did.
test: lint
	$(PYTEST) $(PARALLEL) -m "not ($(SERIAL))"; status=$$?; \
	$(PYTEST) -p no:xdist -m "$(SERIAL)" && exit $$status

# The fast tier for contributors: every unmarked test, in parallel (about a minute).  The
# lab-store tests (marker postgres) are left to `make test`: each worker would start its own
# PostgreSQL (about 4 s) and a machine without Debian's postgresql would only skip them.
check: lint
	$(PYTEST) $(PARALLEL) -m "not ($(SERIAL) or slow or postgres)"

# Rewrite the console's SVG snapshots (tests/app/__snapshots__/) after a deliberate change to
# the screens; look at them before committing.  Serial, so one process writes them.
snapshots: install
	$(PYTEST) -p no:xdist tests/app/test_console_snapshots.py --snapshot-update

bench: install
	$(BIN)/python -m pip install --quiet -e '.[test,benchmark]'
	$(BIN)/python benchmarks/run_all.py

# The seed paper's two experiments on the simulated bench, its Table 2 and Figs. 3, 5, 6
# beside ours: paper-reproduction.html (about 2 min).  ARGS: e.g. ARGS="--seeds 1".
paper: install
	$(BLAS_ONE) $(BIN)/python benchmarks/paper_reproduction.py $(ARGS)

nightly: install
	$(BIN)/magbench nightly --out nightly

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
