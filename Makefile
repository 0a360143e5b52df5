# The two commands of the quickstart: `make demo` (main job) and `make test` (test suite).
# Both create .venv on first use and install the project into it.
PYTHON ?= python3
VENV ?= .venv
# The CPU build of torch that lies on disk on our machines. Elsewhere choose your own:
#   make demo TORCH_SPEC=            (keep whatever torch pip resolves / is installed)
#   make demo TORCH_SPEC='torch==2.5.1+cpu'
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-all lint bench bench-admm clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(if $(TORCH_SPEC),$(PY) -m pip install '$(TORCH_SPEC)')
	$(PY) -m pip install -e '.[dev]'
	touch $(STAMP)

# A short MATRPO training of Cooperative Navigation (N = 3) over Zenoh with an embedded router:
# separate processes for the router, the env server and each agent; leaves runs/demo/.
DEMO_ARGS ?= --task navigation --agents 3 --iterations 40 --episodes 20 --steps 100 \
	--admm-activations 30 --seed 0 --run-dir runs/demo
demo: $(STAMP)
	$(VENV)/bin/matrpo-run $(DEMO_ARGS)

test: $(STAMP)
	$(PY) -m pytest

test-all: $(STAMP)
	$(PY) -m pytest -m ''

bench: $(STAMP)
	$(PY) benchmarks/bench_env.py

bench-admm: $(STAMP)
	$(PY) benchmarks/bench_admm.py

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

clean:
	rm -rf $(VENV) runs .pytest_cache
