# zsbr: `make demo` runs the pipeline on the embedded default, `make test` runs the suite.
# Both install what they need into .venv first.

VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
ZSBR := $(VENV)/bin/zsbr
INSTALLED := $(VENV)/.installed
export MUJOCO_GL ?= egl
export TF_CPP_MIN_LOG_LEVEL ?= 2

.PHONY: install test test-all demo demo-data ingest bench clean-demo

install: $(INSTALLED)

$(INSTALLED): pyproject.toml Makefile
	python3 -m venv $(VENV)
	$(PIP) install --upgrade pip
	# the CPU wheel on this machine's disk (any other torch spec downloads a CUDA build)
	$(PIP) install torch==2.13.0
	# robosuite without its mink==0.0.5 pin (mink forces numpy<2); its other deps are in pyproject
	$(PIP) install --no-deps robosuite==1.5.2
	$(PIP) install -e '.[test]'
	touch $@

test: install
	$(VENV)/bin/pytest -m "not slow" -q

test-all: install
	$(VENV)/bin/pytest -q

ingest: install
	$(PY) jobs/ingest.py --config jobs/ingest.toml

bench: install
	$(PY) bench/ingest.py

demo: install
	$(PY) jobs/demo.py
