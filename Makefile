# The two commands a newcomer needs: `make serve` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip
# pip prints one warning per missing local index directory; keep the output readable
PIPQ   := $(PIP) install --quiet --disable-pip-version-check

.PHONY: serve test train bench clean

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
	$(BIN)/lecture serve

train: $(VENV)/.installed
	$(BIN)/lecture train

test: $(VENV)/.installed-test
	$(BIN)/pytest

bench: $(VENV)/.installed-test
	$(BIN)/python tests/bench/bench_sessions.py

clean:
	rm -rf $(VENV) .cache lecture-data
