# The two commands of the quickstart: `make demo` (main job) and `make test` (test suite).
# Both create .venv on first use and install the project into it.
PYTHON ?= python3
VENV ?= .venv
# The CPU build of torch that lies on disk on our machines. Elsewhere choose your own:
#   make demo TORCH_SPEC=            (keep the torch already in .venv; none is installed otherwise)
#   make demo TORCH_SPEC='torch==2.13.0+cu126'   (any torch 2.13.x: pyproject.toml's range)
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-all test-oldest lock lint bench bench-admm bench-critic clean

# Exact versions of every package but torch come from the lock (requirements/dev.lock), so a fresh
# clone installs the tested set on any day; torch comes from TORCH_SPEC.
# The locks are resolved for Python 3.11: $(call check_python,INTERPRETER,VENV) refuses another
# one (the venv's own once it exists) before anything is installed.
check_python = @$(1) -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' || { \
	echo "make: the locks are resolved for Python 3.11, and $(1) is" \
	    "$$($(1) --version 2>/dev/null || echo not found): run make PYTHON=python3.11 ..." \
	    "(after rm -rf $(2) if $(2) was made with another Python)" >&2; exit 1; }
venv_python = $(if $(wildcard $(1)/bin/python),$(1)/bin/python,$(PYTHON))

# The project itself is built with the lock's setuptools (--no-build-isolation), not the newest
# release pip would fetch into an isolated build environment.
$(STAMP): pyproject.toml requirements/dev.lock
	$(call check_python,$(call venv_python,$(VENV)),$(VENV))
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(if $(TORCH_SPEC),$(PY) -m pip install '$(TORCH_SPEC)')
	$(PY) -m pip install -r requirements/dev.lock
	$(PY) -m pip install --no-build-isolation --no-deps -e .
	touch $(STAMP)

# Re-resolve the locks to the newest releases the ranges of pyproject.toml allow (then run
# `make test` and commit requirements/ if it passes). LOCK_UPGRADE= keeps current pins where
# they still fit, e.g. after adding a dependency.
LOCK_UPGRADE ?= --upgrade
PIP_COMPILE = CUSTOM_COMPILE_COMMAND='make lock' $(PY) -m piptools compile --quiet \
	--strip-extras --unsafe-package torch --no-emit-index-url \
	--no-emit-find-links $(LOCK_UPGRADE)
lock: $(STAMP)
	$(PIP_COMPILE) -o requirements/base.lock pyproject.toml requirements/torch.in \
		requirements/build.in
	$(PIP_COMPILE) --extra dev -c requirements/base.lock -o requirements/dev.lock \
		pyproject.toml requirements/torch.in requirements/build.in
	$(PIP_COMPILE) --extra dev -o requirements/oldest.txt pyproject.toml requirements/oldest.in \
		requirements/build.in

# The suite on the oldest releases the ranges allow (requirements/oldest.txt), in its own venv.
# After a change of requirements/oldest.txt: rm -rf .venv-oldest (pip does not remove packages).
OLDEST_VENV ?= .venv-oldest
test-oldest:
	$(call check_python,$(call venv_python,$(OLDEST_VENV)),$(OLDEST_VENV))
	test -x $(OLDEST_VENV)/bin/python || $(PYTHON) -m venv $(OLDEST_VENV)
	$(if $(TORCH_SPEC),$(OLDEST_VENV)/bin/python -m pip install '$(TORCH_SPEC)')
	$(OLDEST_VENV)/bin/python -m pip install -r requirements/oldest.txt
	$(OLDEST_VENV)/bin/python -m pip install --no-build-isolation --no-deps -e .
	MATRPO_LOCK=requirements/oldest.txt $(OLDEST_VENV)/bin/python -m pytest $(PYTEST_JOBS)

# A short MATRPO training of Cooperative Navigation (N = 3) over Zenoh with an embedded router:
# separate processes for the router, the env server and each agent; leaves runs/demo/.
DEMO_ARGS ?= --task navigation --agents 3 --iterations 40 --episodes 20 --steps 100 \
	--admm-activations 30 --seed 0 --run-dir runs/demo --overwrite
demo: $(STAMP)
	$(VENV)/bin/matrpo-run $(DEMO_ARGS)

# make test runs the default suite on TEST_JOBS pytest-xdist workers, each taking whole files
# (a file's module fixtures, such as its router, start once); TEST_JOBS=0 runs it in one process.
TEST_JOBS ?= 2
PYTEST_JOBS = -n $(TEST_JOBS) --dist loadfile
test: $(STAMP)
	$(PY) -m pytest $(PYTEST_JOBS)

test-all: $(STAMP)
	$(PY) -m pytest -m ''

bench: $(STAMP)
	$(PY) benchmarks/bench_env.py

bench-admm: $(STAMP)
	$(PY) benchmarks/bench_admm.py

bench-critic: $(STAMP)
	$(PY) benchmarks/bench_critic.py

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

clean:
	rm -rf $(VENV) $(OLDEST_VENV) runs .pytest_cache
