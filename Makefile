# Two commands: `make demo` and `make test`. Each sets up .venv when needed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.supergf-installed
SHARED := $(abspath ../shared)

# Tests and CI find ../shared through these; when it is missing the tests that need it skip loudly.
ifneq ($(wildcard $(SHARED)/weights),)
export SUPERGF_WEIGHTS_DIR ?= $(SHARED)/weights
endif
ifneq ($(wildcard $(SHARED)),)
export SUPERGF_SHARED_DIR ?= $(SHARED)
endif

.PHONY: demo test test-slow bench

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first and pinned: the CPU build that lies on disk; anything else pulls CUDA.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev,cluster]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/supergf demo --out demo-output

test: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

test-slow: $(STAMP)
	$(PY) -m pytest -m slow $(PYTEST_ARGS)

bench: $(STAMP)
	$(VENV)/bin/supergf bench
