# The two commands a newcomer needs: `make serve` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip
# pip prints one warning per missing local index directory; keep the output readable
PIPQ   := $(PIP) install --quiet --disable-pip-version-check
# where `make serve` listens: `make serve PORT=8010`, `make serve HOST=0.0.0.0`
HOST   ?= 127.0.0.1
PORT   ?= 8000

.PHONY: serve test test-fast lint train bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# torch is pinned to the CPU build that lies on disk; installing it first means nothing later
# asks for a (multi-GB) CUDA build
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(PIPQ) torch==2.13.0
	$(PIPQ) -e .
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed
	$(PIPQ) -e '.[test]'
	touch $@

serve: $(VENV)/.installed
	$(BIN)/lecture serve --host $(HOST) --port $(PORT)

train: $(VENV)/.installed
	$(BIN)/lecture train

test: $(VENV)/.installed-test
	$(BIN)/pytest

# the quick tier while working: no browser, no long statistical runs (about a minute)
test-fast: $(VENV)/.installed-test
	$(BIN)/pytest -m "not slow and not browser"

# style and types, as CI checks them
lint: $(VENV)/.installed-test
	$(BIN)/ruff check server sims labs tests
	$(BIN)/mypy

# every SPEC §10 figure beside its target and same-run baseline (< 15 min; BENCHMARKS.md)
bench: $(VENV)/.installed-test
	$(BIN)/python tests/bench/run_all.py

clean:
	rm -rf $(VENV) .cache lecture-data
