# backchannel: every command a developer or CI runs. `make demo` and `make test` set everything up
# from nothing (a Python >= 3.11 and apt are all they assume).

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml Makefile | sha1sum | cut -c1-12)
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: demo test test-fast bench lint format typecheck system-deps clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# torch is pinned to the CPU build that this machine keeps on disk, so no multi-GB CUDA build is pulled.
$(STAMP): pyproject.toml Makefile | $(BIN)/python
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e ".[dev]"
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

# espeak-ng speaks the real synthetic speech that the tests, the demo and the benchmarks analyse.
system-deps:
	@command -v espeak-ng >/dev/null 2>&1 || { \
		echo "installing espeak-ng (apt)"; \
		$(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq espeak-ng >/dev/null; }

demo: $(STAMP) system-deps
	$(BIN)/python scripts/demo.py --out demo-output

test: $(STAMP) system-deps
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/pytest

test-fast: $(STAMP) system-deps
	$(BIN)/pytest -m "not slow" -x -q

bench: $(STAMP) system-deps
	$(BIN)/python benchmarks/features.py
	$(BIN)/python benchmarks/corpus.py
	$(BIN)/python benchmarks/sim.py
	$(BIN)/python benchmarks/dataset.py

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

typecheck: $(STAMP)
	$(BIN)/mypy

clean:
	rm -rf $(VENV) demo-output benchmarks/.cache .pytest_cache .mypy_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
