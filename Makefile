# Two commands for a newcomer: `make run` and `make test`. Both create .venv if it is missing
# and install the project into it first.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: install run test lint lint-imports bench mutation clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "Python >= 3.11 is required, found " + sys.version.split()[0] + " (set PYTHON=...)")'
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/groundstation sim

# the suite in two parts at once (tests/conftest.py): the real-time flights one at a time at normal
# priority, and beside them everything not on the wall clock on both cores at the lowest priority
# (nice 19), which only takes what the flights leave, so that a busy core never decides a
# real-time test; the second part's output follows the first's. Both always run. One OpenBLAS
# thread per process, as the groundstation command sets it (three test processes share two cores).
test: $(STAMP)
	$(VENV)/bin/ruff check .
	@export OPENBLAS_NUM_THREADS=$${OPENBLAS_NUM_THREADS:-1}; status=0; \
	nice -n 19 $(PY) -m pytest -m "not realtime" -n 2 --durations=10 > .test-lockstep.log 2>&1 & lockstep=$$!; \
	$(PY) -m pytest -m realtime --durations=10 || status=1; \
	wait $$lockstep || status=1; \
	echo "---- the tests not on the wall clock (both cores, nice 19) ----"; cat .test-lockstep.log; \
	exit $$status

lint: $(STAMP)
	$(VENV)/bin/ruff check .

# the import contracts (pyproject [tool.importlinter]); a bare `lint-imports` in a checkout cannot
# see the product folders (they are groundstation.* only once installed), so the test builds that
# layout out of links first and runs the contracts there
lint-imports: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider tests/test_architecture.py

bench: $(STAMP)
	$(VENV)/bin/groundstation bench sim --json bench-sim.json

# mutation testing, outside CI (docs/MUTATION.md): a seeded sample of each core module's mutants,
# each against its module's own tests, in a copy of the tree (4-14 minutes on two cores)
mutation: $(STAMP)
	$(PY) -m pip install --quiet -e '.[mutation]'
	$(VENV)/bin/groundstation bench mutation --json bench-mutation.json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache .test-lockstep.log
