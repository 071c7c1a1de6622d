# lapsight: two commands on a fresh machine (README.md):
#   make demo   set up .venv, render the built-in synthetic suturing session, print the outputs
#   make test   set up .venv (with the test tools) and run the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
TSTAMP := $(VENV)/.installed-test

.PHONY: demo test test-loaded lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml setup.py src/lapsight/sources/_jpeg_build.py | $(BIN)/python libjpeg
	$(BIN)/python -m pip install --quiet -e .
	touch $@

# The tracker's kernels built ahead of time, and numba's cache of them (src/lapsight/kernels.py):
# again whenever a kernel's source changes (until then a changed one runs on numba's JIT).
KERNELS    := $(VENV)/.kernels
KERNEL_SRC := src/lapsight/detection/_scan.py src/lapsight/pose/_pivot.py src/lapsight/pose/_rts.py \
	src/lapsight/tracking/_kf.py \
	src/lapsight/kernels.py src/lapsight/_kernels_build.py
# Also lapsight's bytecode, written even where PYTHONDONTWRITEBYTECODE is set (as on CI): a run's
# start-up then compiles no source (0.07 s of a 0.4 s start-up, lapsight bench pipeline).
$(KERNELS): $(KERNEL_SRC) $(STAMP)
	$(BIN)/python -c "from lapsight._kernels_build import main; main()"
	$(BIN)/python -m compileall -q src/lapsight >/dev/null
	touch $@

$(TSTAMP): pyproject.toml $(KERNELS)
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

# The cropped JPEG decoder (src/lapsight/sources/_jpeg_build.py) is compiled at install time
# against libjpeg-turbo's headers: Debian's libjpeg62-turbo-dev (and gcc) when they are missing.
.PHONY: libjpeg
libjpeg:
	@if [ -f /usr/include/jpeglib.h ] && command -v cc >/dev/null; then \
		:; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq gcc libjpeg62-turbo-dev >/dev/null; \
	else \
		echo "note: libjpeg's headers (jpeglib.h) or a C compiler are missing and cannot be installed here"; \
		echo "      (needs root and apt-get): install gcc and libjpeg62-turbo-dev, else the install fails"; \
	fi

demo: $(KERNELS)
	$(BIN)/lapsight demo

# The dashboard's browser tests drive Debian's chromium (never a downloaded browser).
CHROMIUM ?= /usr/bin/chromium

$(CHROMIUM):
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	else \
		echo "note: $(CHROMIUM) is missing and cannot be installed here (needs root and apt-get):"; \
		echo "      the browser tests will be skipped; install Debian's chromium to run them"; \
	fi

# The sessions store's PostgreSQL tests start throwaway clusters from Debian's server programs
# (src/lapsight/bench/pgserver.py; never a downloaded build): initdb on PATH or under
# /usr/lib/postgresql/<version>/bin, else Debian's postgresql package.
.PHONY: postgresql
postgresql:
	@if command -v initdb >/dev/null || ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then \
		:; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null; \
	else \
		echo "note: PostgreSQL's initdb is missing and cannot be installed here (needs root and apt-get):"; \
		echo "      the PostgreSQL tests will be skipped; install Debian's postgresql to run them"; \
	fi

# The static checks first (seconds), then the suite: docs/architecture.md, "Habits". The suite
# runs on TEST_WORKERS processes (pytest-xdist; each test file on one of them, so its module
# fixtures are built once): 2, the cores of a CI machine.
TEST_WORKERS ?= 2
test: $(TSTAMP) | $(CHROMIUM) postgresql
	$(BIN)/python -m ruff check src tests scripts
	$(BIN)/python -m ruff format --check src tests scripts
	$(BIN)/python -m mypy
	$(BIN)/lint-imports --no-cache --no-logo
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# The suite (or LOADED_TESTS) while both cores are kept busy by a bounded background load
# (scripts/busy.py): a shared CI machine. No test may depend on the machine's speed.
LOADED_TESTS ?=
test-loaded: $(TSTAMP) | $(CHROMIUM) postgresql
	$(BIN)/python scripts/busy.py --max-s 1800 -- $(BIN)/python -m pytest -q $(LOADED_TESTS)

lint: $(TSTAMP)
	$(BIN)/python -m ruff check src tests scripts
	$(BIN)/python -m ruff format --check src tests scripts
	$(BIN)/python -m mypy
	$(BIN)/lint-imports --no-cache --no-logo

bench: $(KERNELS)
	$(BIN)/lapsight bench render

clean:
	rm -rf $(VENV) runs .pytest_cache
