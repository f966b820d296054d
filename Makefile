# The two commands of the README: `make paper` (the paper reproduction) and `make test`.
# Each creates .venv if it is missing and installs the project into it.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: paper test lint pytest install bench bench-save bench-compare guard baseline clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q --prefer-binary -e '.[all,test]'
	touch $(STAMP)

install: $(STAMP)

paper: $(STAMP)
	$(BIN)/mpcbench paper --out runs/paper --overwrite

test: lint pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

pytest: $(STAMP)
	$(BIN)/python -m pytest -q

# Micro-benchmarks of one warm-started MPC step per backend (not part of `make test`).
bench: $(STAMP)
	$(BIN)/python -m pytest tests/benchmarks --benchmark-only -q --benchmark-sort=mean \
		--benchmark-columns=median,min,max,rounds

bench-save: $(STAMP)
	$(BIN)/python -m pytest tests/benchmarks --benchmark-only -q --benchmark-autosave

# Fails when a backend's median got 15% slower than the last saved benchmark run.
bench-compare: $(STAMP)
	$(BIN)/python -m pytest tests/benchmarks --benchmark-only -q --benchmark-compare \
		--benchmark-compare-fail=median:15%

# CI guard: the small grid against the committed baseline; quality regressions fail,
# speed differences are reported only (CI machines differ).
guard: $(STAMP)
	$(BIN)/mpcbench run examples/ci-grid.toml --out runs/ci --overwrite --no-history --quiet
	$(BIN)/mpcbench compare baselines/ci runs/ci --no-fail-on-speed --out runs/ci/compare

baseline: $(STAMP)
	$(BIN)/mpcbench run examples/ci-grid.toml --out baselines/ci --overwrite --no-history --quiet

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
