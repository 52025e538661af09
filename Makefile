# rpod — set-up and main jobs. A fresh machine needs only Python 3.10+, pip and gcc.
#   make pipeline   export, codegen, compile, SIL and benchmark the shipped policy (build/apollo/)
#   make test       the test suite
#   make bench      latency benchmarks (pytest-benchmark JSON + the native C bench)
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.rpod-installed

.PHONY: setup test lint pipeline bench train clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch is pinned to the CPU wheel (torch==2.13.0); a looser pin would pull a multi-GB CUDA build
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check rpod train export sil tests benchmarks

pipeline: $(STAMP)
	$(BIN)/rpod pipeline --out build/

bench: $(STAMP)
	mkdir -p build
	$(BIN)/python -m pytest benchmarks -q --benchmark-only --benchmark-json=build/bench.json -p no:cacheprovider

train: $(STAMP)
	$(BIN)/rpod train --config configs/apollo.toml --out runs/apollo --seed 1

clean:
	rm -rf build .pytest_cache .benchmarks
