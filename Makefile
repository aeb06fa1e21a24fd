# pair-jax: `make setup` once, then `make train ENV=push` or `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
ENV ?= push
ARGS ?=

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
	$(PY) -m pytest -q

test-slow: setup  ## only the tests marked slow (long MJX compiles, learning runs)
	$(PY) -m pytest -q -m slow

test-all: setup  ## every test, the slow ones too
	$(PY) -m pytest -q -m ''

bench: setup  ## throughput benchmark (meant for the GPU machine)
	$(PY) benchmarks/throughput.py $(ARGS)

clean:
	rm -rf $(VENV) .jax_cache .pytest_cache
