# rpod — set-up and main jobs. A fresh machine needs only Python 3.11+, pip and gcc.
#   make pipeline   export, codegen, compile, certify, SIL and benchmark the shipped policy (build/apollo/)
#   make train      train the shipped policy's recipe again (seed 3, as models/apollo/MODEL_CARD.md says)
#   make wheel      sdist + wheel into dist/ (python -m build); `pip install dist/rpod-*.whl` runs anywhere
#   make test       the test suite
#   make bench      latency benchmarks (pytest-benchmark JSON + the native C bench)
#   make verify-c   qualification gate of the generated C (MISRA, analyzers, coverage, sanitizers, fuzzing,
#                   Cortex-M targets, planted defects): build/verify-c/report.{md,json}; fails on a failed check
#   make pil        processor in the loop: 20 docking runs on Cortex-M7, M4F and M3 under QEMU (build/pil/)
#   make lint       ruff and mypy
#   make measure    every measurement docs/results.md reports (pipeline, PIL float/int16/RTA, int16 SIL and
#                   Monte Carlo, fault campaign, RTA cost) into build/, then make results (tens of minutes)
#   make results    docs/results.md from the JSON the commands wrote
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.rpod-installed

.PHONY: setup test lint pipeline bench train verify-c pil measure results wheel clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first, pinned to the local CPU wheel (pyproject.toml only asks for torch>=2.3,<3, so rpod installs
	# beside a user's own torch; left to the range, pip could pull a multi-GB CUDA build)
	$(BIN)/pip install --quiet --disable-pip-version-check torch==2.13.0
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

# two worker processes (pytest-xdist), each test file on one of them (its module fixtures built once)
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# ruff (pyproject [tool.ruff]) over the sources and tests, then mypy over the package as installed: the stage
# folders are linked under build/typecheck/rpod (rpod.train = train/, ...), where mypy looks ([tool.mypy]).
LINT_PATHS := rpod train certify export sil faults qualify tests benchmarks
STAGES     := train certify export sil faults qualify
lint: $(STAMP)
	$(BIN)/python -m ruff check $(LINT_PATHS)
	rm -rf build/typecheck && mkdir -p build/typecheck/rpod
	for f in rpod/*; do ln -s ../../../$$f build/typecheck/rpod/; done
	for s in $(STAGES); do ln -s ../../../$$s build/typecheck/rpod/$$s; done
	$(BIN)/python -m mypy

pipeline: $(STAMP)
	$(BIN)/rpod pipeline --out build/

bench: $(STAMP)
	mkdir -p build
	$(BIN)/python -m pytest benchmarks -q --benchmark-only --benchmark-json=build/bench.json -p no:cacheprovider

verify-c: $(STAMP)
	$(BIN)/python -m rpod.qualify.gate --out build/verify-c

pil: $(STAMP)
	$(BIN)/rpod export --policy models/apollo/policy.pt --out build/apollo/policy.onnx --quiet
	$(BIN)/rpod codegen build/apollo/policy.onnx --out build/apollo/c --quiet
	$(BIN)/rpod pil --target cortex-m7 --target cortex-m4f --target cortex-m3 --runs 20 --c-dir build/apollo/c \
		--out build/pil

train: $(STAMP)
	$(BIN)/rpod train --config configs/apollo.toml --out runs/apollo --seed 3

# The commands of rpod.sim.results.SOURCES (but `rpod ship`, which the model card's results come from), in
# data-flow order; tests/core/test_results.py checks that the two lists agree.
measure: $(STAMP)
	$(BIN)/rpod pipeline --out build/
	$(BIN)/rpod pil --target cortex-m7 --target cortex-m4f --target cortex-m3 --runs 20 --c-dir build/apollo/c --out build/pil
	$(BIN)/rpod codegen build/apollo/policy.onnx --out build/apollo/c16 --precision int16
	$(BIN)/rpod sil --c-dir build/apollo/c16 --out build/sil16
	$(BIN)/rpod pil --target cortex-m7 --target cortex-m4f --target cortex-m3 --runs 20 --c-dir build/apollo/c16 --out build/pil16
	$(BIN)/rpod mc --controller c --c-dir build/apollo/c16 --range test --runs 1000 --seed 2026 --json build/mc16/test.json
	$(BIN)/rpod mc --controller c --c-dir build/apollo/c16 --range edge --json build/mc16/edge.json
	$(BIN)/rpod faults --runs 200 --out build/faults
	$(BIN)/rpod codegen build/apollo/policy.onnx --out build/rta_c --rta configs/apollo.toml
	$(BIN)/rpod rta-cost --c-dir build/rta_c --json build/rta_cost.json
	$(BIN)/rpod pil --rta --c-dir build/rta_c --target cortex-m7 --target cortex-m4f --target cortex-m3 --runs 20 --out build/pil_rta
	$(MAKE) results

# docs/results.md and the README's results table from the model card and the JSON the commands wrote under
# build/ (rpod.sim.results.SOURCES: each with the command that writes it; a missing one is named on the page);
# the files read are kept in docs/measured/.
results: $(STAMP)
	$(BIN)/python -m rpod.sim.results --build build --model models/apollo --out docs/results.md \
		--readme README.md --keep docs/measured

wheel: $(STAMP)
	$(BIN)/python -m build --outdir dist .

clean:
	rm -rf build dist .pytest_cache .benchmarks
