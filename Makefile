# pair-jax: `make setup` once, then `make train ENV=push` or `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
ENV ?= push
ARGS ?=
# pytest processes (pytest-xdist); each test file runs whole in one of them, so its
# module-scoped compiled fixtures compile once. WORKERS=0: one process
WORKERS ?= 2
PYTEST := $(PY) -m pytest -q -n $(WORKERS) --dist loadfile

.PHONY: setup train evaluate test test-slow test-all bench clean

STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)  ## install the package and test tools into .venv (CPU jax)

train: setup  ## train ENV (push, ...) from its paper preset; ARGS="--ppo.num-envs 2048 ..."
	$(PY) -m pair_jax train --env $(ENV) $(ARGS)

evaluate: setup  ## evaluate RUN=runs/<name>
	$(PY) -m pair_jax evaluate $(RUN) $(ARGS)

test: setup  ## the CI test suite (fast CPU tests)
	$(PYTEST)

test-slow: setup  ## only the tests marked slow (long MJX compiles, learning runs)
	$(PYTEST) -m slow

test-all: setup  ## every test, the slow ones too
	$(PYTEST) -m ''

bench: setup  ## throughput benchmark (meant for the GPU machine)
	$(PY) benchmarks/throughput.py $(ARGS)

clean:
	rm -rf $(VENV) .jax_cache .pytest_cache
