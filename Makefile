# The two commands of the README: `make paper` (the paper reproduction) and `make test`.
# Each creates .venv if it is missing and installs the project into it.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: paper test test-slow lint pytest install acados report-check bench bench-save bench-compare guard baseline clean

# acados from source (a tarball or a checkout with its submodules), into .acados/, with
# acados_template installed into the venv and a t_renderer that needs no download.
ACADOS_SRC   ?= ../shared/vendor/acados/acados-21376cb.tar.gz
ACADOS_DIR   := .acados/acados
ACADOS_STAMP := .acados/.built-stamp

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q --prefer-binary -e '.[all,test]'
	touch $(STAMP)

install: $(STAMP)

acados: $(ACADOS_STAMP)

$(ACADOS_STAMP): $(STAMP)
	rm -rf .acados && mkdir -p .acados
	if [ -d "$(ACADOS_SRC)" ]; then cp -r "$(ACADOS_SRC)" $(ACADOS_DIR); else tar xzf "$(ACADOS_SRC)" -C .acados; fi
	cmake -S $(ACADOS_DIR) -B $(ACADOS_DIR)/build -DCMAKE_BUILD_TYPE=Release > .acados/cmake.log
	cmake --build $(ACADOS_DIR)/build --target install -j2 > .acados/build.log
	$(BIN)/python -m pip install -q --prefer-binary -e $(ACADOS_DIR)/interfaces/acados_template pytera
	$(BIN)/python tools/t_renderer.py --install $(ACADOS_DIR)/bin/t_renderer
	touch $@

paper: $(STAMP)
	$(BIN)/mpcbench paper --out runs/paper --overwrite

# The reports as a reader sees them: the paper's and a speed run's report.html opened in
# headless Chromium at 1400x900 (no sideways scroll, images at >= half size, text >= 9 px, no
# network request), full-page screenshots in runs/paper/screenshots/ and runs/speed/screenshots/.
# Debian's chromium is installed when missing (apt-get, as root or through sudo); playwright
# (PyPI, in the test extra) drives it, pointed at that executable.
SUDO := $(shell test "$$(id -u)" = 0 || echo sudo)
report-check: $(STAMP)
	command -v chromium >/dev/null || { $(SUDO) apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq chromium >/dev/null; }
	$(BIN)/python -c "import playwright" 2>/dev/null || $(BIN)/python -m pip install -q --prefer-binary playwright
	$(BIN)/mpcbench paper --out runs/paper --overwrite --quiet
	$(BIN)/mpcbench run examples/speed.toml --out runs/speed --overwrite --no-history --quiet
	$(BIN)/mpcbench report runs/paper --check
	$(BIN)/mpcbench report runs/speed --check

# `make test`: lint and every test but those marked slow (kill points at every write, wheel
# builds, code generation; about 3 minutes); `make test-slow` runs those (.ci/run runs both).
test: lint pytest

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

pytest: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

# Micro-benchmarks of one warm-started MPC step per backend (not part of `make test`).
bench: $(STAMP)
	$(BIN)/python -m pytest tests/benchmarks --benchmark-only -q --benchmark-sort=mean \
		--benchmark-columns=median,min,max,rounds
	MPCBENCH_BENCH_OWN_PROCESS=1 $(BIN)/python -m pytest tests/benchmarks --benchmark-only -q \
		--benchmark-columns=median,min,max,rounds -W ignore::DeprecationWarning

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
	rm -rf $(VENV) runs .acados .pytest_cache .mypy_cache .ruff_cache
