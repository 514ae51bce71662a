# ParallelCBF developer commands. `make test` and `make demo` create .venv on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo demo-uav safety-demo test test-fast lint typecheck bench server serve deploy worker clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# the smoke campaign's pipeline on Prefect's embedded mode: collection, ledger, audit gate
demo: $(STAMP)
	$(VENV)/bin/parallelcbf run pipeline --campaign campaigns/smoke.yaml --runs-dir runs

# the same gated pipeline on the 3-D MuJoCo quadrotor (about 3 minutes on 2 cores)
demo-uav: $(STAMP)
	$(VENV)/bin/parallelcbf run pipeline --campaign campaigns/mujoco-smoke.yaml --runs-dir runs

# filtered rollouts of naive nominal policies in every scene (the safety layer alone)
safety-demo: $(STAMP)
	$(VENV)/bin/parallelcbf demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .

typecheck: $(STAMP)
	$(VENV)/bin/mypy --strict parallelcbf_core ledger tasks flows

# ruff, then every test on every core (pytest-xdist, whole files, the longest first; the ten
# slowest listed at the end) with mypy --strict beside them (one process: it would otherwise
# leave a core idle for its ~45 s on a fresh clone); fails if the tests or the types fail
test: lint
	@log=$$(mktemp); $(VENV)/bin/mypy --strict parallelcbf_core ledger tasks flows >$$log 2>&1 & \
	types=$$!; \
	$(VENV)/bin/pytest -q -n auto --dist loadfile --no-loadscope-reorder --durations=10; \
	tests=$$?; wait $$types; typed=$$?; echo "mypy --strict:"; cat $$log; rm -f $$log; \
	test $$tests -eq 0 && test $$typed -eq 0

# the inner loop (under 1.5 minutes on 2 cores): the library's unit and property tests with a
# quarter of the property examples; no sweeps, no flows, examples or docs commands
test-fast: $(STAMP)
	PARALLELCBF_TEST_FAST=1 $(VENV)/bin/pytest -q -n auto --dist loadfile --no-loadscope-reorder -m "not slow and not integration"

# a local Prefect server (its SQLite database in ./.prefect, beside the project, so another
# Prefect install's ~/.prefect never gets in the way) with its dashboard on http://127.0.0.1:4200
server: $(STAMP)
	PREFECT_HOME=$(CURDIR)/.prefect PREFECT_SERVER_ANALYTICS_ENABLED=false DO_NOT_TRACK=1 \
		$(VENV)/bin/prefect server start --host 127.0.0.1 --port 4200

API := PREFECT_API_URL=http://127.0.0.1:4200/api DO_NOT_TRACK=1

# serve the scheduled deployments (nightly smoke, weekly paper) against that server
serve: $(STAMP)
	$(API) $(PY) deployments/serve.py

# or register the same deployments for a `process` work pool (deployments/prefect.yaml) ...
deploy: $(STAMP)
	$(API) $(VENV)/bin/prefect work-pool create parallelcbf-process --type process --overwrite
	$(API) $(VENV)/bin/prefect --no-prompt deploy --all --prefect-file deployments/prefect.yaml

# ... and start a worker that runs them
worker: $(STAMP)
	$(API) $(VENV)/bin/prefect worker start --pool parallelcbf-process

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache .hypothesis
