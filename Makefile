# Two entry points for a fresh machine: `make run` and `make test`.
# Each creates .venv and installs the project into it when missing.
# The newest Python 3.11+ on the PATH that runs (pyenv shims of versions
# that are not selected fail), or PYTHON=... on the command line.
PYTHON ?= $(shell for p in python3.14 python3.13 python3.12 python3.11 python3; do \
	$$p -c 'import sys; assert sys.version_info >= (3, 11)' 2>/dev/null && { echo $$p; break; }; done)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= out/default

.PHONY: run test lint browser ts-mcap bench coverage mutants clean

$(STAMP): pyproject.toml
	@test -n "$(PYTHON)" || { echo "make: no Python 3.11 or newer found (set PYTHON=...)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/hvsc run --out $(OUT)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# The report test's headless Chromium (Debian's package), installed as the
# SocketCAN VM's tools are: apt-get as root (CI). Without root or network the
# browser test is skipped, and says why.
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    { DEBIAN_FRONTEND=noninteractive apt-get update -qq && \
	      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } || \
	    echo "make: apt-get could not install chromium: the browser test will be skipped"; \
	  else echo "make: chromium missing and not root: the browser test will be skipped"; fi; }

# The TypeScript MCAP reader the log tests compare with (tools/ts_mcap:
# Foxglove's @mcap/core and decompressors at the versions its committed lock
# file pins), installed with the machine's npm from the registry or npm's
# cache; no install script runs. Without Node.js those tests are skipped, and
# say why; a failed install fails here.
TS_MCAP := tools/ts_mcap/node_modules/.package-lock.json
$(TS_MCAP): tools/ts_mcap/package.json tools/ts_mcap/package-lock.json
	@if command -v npm >/dev/null 2>&1; then \
	  npm ci --prefix tools/ts_mcap --prefer-offline --no-audit --no-fund --ignore-scripts \
	    --loglevel=error; \
	else echo "make: npm missing: the TypeScript MCAP reader tests will be skipped"; fi

ts-mcap: $(TS_MCAP)

# Three phases, each timed (tools/phases.py): lint, the host tests, the
# SocketCAN tests (natively where vcan0 exists, else in the VM: hvsc/vm/).
test: $(STAMP) browser ts-mcap
	$(BIN)/python tools/phases.py \
		"lint=$(MAKE) --no-print-directory lint" \
		"host=$(BIN)/python -m pytest -n auto -m 'not socketcan'" \
		"vm=$(BIN)/python -m hvsc.vm socketcan-tests -q"

# Line coverage of the host tests (the SocketCAN tests run in the VM).
coverage: $(STAMP)
	$(BIN)/python -m coverage erase
	$(BIN)/python -m coverage run -m pytest -q -m "not socketcan" -p no:cacheprovider
	$(BIN)/python -m coverage combine -q
	$(BIN)/python -m coverage report --skip-empty

# Deliberate mutations of guarded formulas; each must be killed by its test.
mutants: $(STAMP)
	$(BIN)/python tools/mutants.py

bench: $(STAMP)
	for b in bench/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache tools/ts_mcap/node_modules
