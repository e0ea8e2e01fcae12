# zsbr: `make demo` runs the pipeline on the embedded default, `make test` runs the suite.
# Both install what they need into .venv first.

VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
ZSBR := $(VENV)/bin/zsbr
INSTALLED := $(VENV)/.installed
export MUJOCO_GL ?= egl
export TF_CPP_MIN_LOG_LEVEL ?= 2

.PHONY: install system-deps lint test test-fast demo ingest embed models-tiny bench bench-ingest bench-embed bench-retrieve bench-search bench-train bench-concurrency bench-scale paper

install: $(INSTALLED)

# Headless Chromium renders the retrieval report in tests/retrieve/test_report.py (Debian package).
system-deps:
	@command -v chromium >/dev/null || (apt-get update && apt-get install -y --no-install-recommends chromium)

$(INSTALLED): pyproject.toml Makefile
	python3 -m venv $(VENV)
	$(PIP) install --upgrade pip
	# the CPU wheel on this machine's disk (any other torch spec downloads a CUDA build)
	$(PIP) install torch==2.13.0
	# robosuite without its mink==0.0.5 pin (mink forces numpy<2); its other deps are in pyproject
	$(PIP) install --no-deps robosuite==1.5.2
	# robomimic's own reader, for the tests that read zsbr's exports with it (its torch/torchvision
	# pins would replace the CPU wheel; what its dataset code imports is installed already)
	$(PIP) install --no-deps robomimic==0.3.0
	# every extra (the core alone: `pip install .`; see pyproject.toml) and the test tools
	$(PIP) install -e '.[all,test]'
	touch $@

# The linter and the formatter's check (rules in pyproject.toml's [tool.ruff]); `ruff format .`
# and `ruff check --fix .` repair most of what they report.
lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# The whole suite (what CI runs), after the lint, in two passes: all but the tests marked serial on
# PYTEST_WORKERS pytest-xdist workers, a test file to a worker (tests/conftest.py orders the files),
# then the serial ones (bounds on time, racing processes) alone. Each pass prints its 20
# slowest tests (pyproject's addopts); the target fails when either pass fails, and pytest's exit
# code 5 (no test collected) fails it too.
PYTEST_WORKERS ?= 2
PARALLEL := -n $(PYTEST_WORKERS) --dist loadfile --no-loadscope-reorder
test: install system-deps lint
	status=0; \
	$(VENV)/bin/pytest -q $(PARALLEL) -m "not serial" || status=$$?; \
	$(VENV)/bin/pytest -q -m serial || status=$$?; \
	exit $$status

# For developers: the suite less the tests marked slow (each over ~10 s on the 2-core host).
test-fast: install system-deps
	status=0; \
	$(VENV)/bin/pytest -q $(PARALLEL) -m "not slow and not serial" || status=$$?; \
	$(VENV)/bin/pytest -q -m "serial and not slow" || status=$$?; \
	exit $$status

# `make ingest embed`: the user's whole batch run over jobs/ingest.toml and jobs/embed.toml.
ingest: install
	$(PY) jobs/ingest.py --config jobs/ingest.toml

# `make embed ENGINE=ray`: every run on a Ray Data actor pool (jobs/embed.toml can say so per run)
embed: install
	$(PY) jobs/embed.py --config jobs/embed.toml $(if $(ENGINE),--engine $(ENGINE))
	$(ZSBR) index  # the search indexes brought up to what was embedded (only above 262,144 vectors)

models-tiny: install
	$(ZSBR) models tiny --out .models/tiny

# Benchmarks: random-weight default-size models measure speed only. The whole set takes about an
# hour on 2 cores (embed ~30 min); run one with e.g. `make bench-embed`.
# `make bench-embed BASELINE=9b09bd4`: the same bench at that commit too, side by side with HEAD
# (several: BASELINE="9b09bd4 HEAD~3"; BASELINE_ROUNDS=2 alternates the order; bench/README.md).
BENCH_BASELINE = $(foreach rev,$(BASELINE),--baseline $(rev))$(if $(BASELINE_ROUNDS), --baseline-rounds $(BASELINE_ROUNDS))

bench: bench-ingest bench-embed bench-retrieve bench-search bench-train bench-concurrency bench-scale

bench-ingest: install
	$(PY) bench/ingest.py $(BENCH_BASELINE)

bench-embed: install
	$(PY) bench/embed.py --frames 32 --bf16-frames 4 $(BENCH_BASELINE)

bench-retrieve: install
	$(PY) bench/retrieve.py $(BENCH_BASELINE)

# 10^6 vectors by default (10^7: BENCH_SEARCH_SIZES=1000000,10000000, a 10 GB file, ~30 min)
bench-search: install
	$(PY) bench/search.py --sizes $(or $(BENCH_SEARCH_SIZES),1000000) $(BENCH_BASELINE)

bench-train: install
	$(PY) bench/train.py --threads 1 $(BENCH_BASELINE)

bench-scale: install
	$(PY) bench/scale.py --frames 32 --batch-size 4 --ingest-gb 1 $(BENCH_BASELINE)

bench-concurrency: install
	$(PY) bench/concurrency.py --models tiny --repeats 2 $(BENCH_BASELINE)
	$(PY) bench/concurrency.py --models default --frames 40 --repeats 1 $(BENCH_BASELINE)

demo: install
	$(PY) jobs/demo.py

# `make paper PRESET=cpu`: the paper's tables (jobs/experiments/paper.toml); smoke | cpu | paper
PRESET ?= smoke
paper: install
	$(ZSBR) experiment jobs/experiments/paper.toml --preset $(PRESET) $(if $(WORKERS),--workers $(WORKERS))
