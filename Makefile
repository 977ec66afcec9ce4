# backchannel: every command a developer or CI runs. `make demo` and `make test` set everything up
# from nothing (a Python >= 3.11 and apt are all they assume).

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
HASH   := $(shell cat pyproject.toml Makefile | sha1sum | cut -c1-12)
RUN_STAMP := $(VENV)/.installed-run-$(HASH)
STAMP  := $(VENV)/.installed-dev-$(HASH)
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: demo test test-fast test-deps bytecode bench lint format typecheck system-deps test-system-deps apt-deps peers pipecat clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# torch is pinned to the CPU build that this machine keeps on disk, so no multi-GB CUDA build is pulled.
# The demo needs only the package and what it runs on; the tests add the dev tools and the peers.
$(RUN_STAMP): pyproject.toml Makefile | $(BIN)/python
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e .
	rm -f $(VENV)/.installed-run-*
	touch $(RUN_STAMP)

# livekit-agents (the extra backchannel[livekit]) sits beside every pin of .venv, so its tests run there.
$(STAMP): $(RUN_STAMP)
	PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 $(BIN)/pip install --quiet -e ".[dev,ray,livekit]"
	rm -f $(VENV)/.installed-dev-*
	touch $(STAMP)

# The peer libraries that cannot share .venv (d3rlpy 2.8.1 pins gymnasium 1.0): their own environment,
# used by the tests and benchmarks that check our exports and figures against them.
PEERS       := .venv-peers
PEERS_STAMP := $(PEERS)/.installed-d3rlpy-2.8.1

$(PEERS_STAMP):
	$(PYTHON) -m venv $(PEERS)
	$(PEERS)/bin/python -m pip install --quiet --upgrade pip
	$(PEERS)/bin/pip install --quiet torch==2.13.0
	$(PEERS)/bin/pip install --quiet d3rlpy==2.8.1
	touch $(PEERS_STAMP)

peers: $(PEERS_STAMP)

# The extra backchannel[pipecat] (agent/pipecat.py: its tests, benchmark and example): its own environment,
# as pipecat-ai pins protobuf < 7 and soundfile 0.13, below what .venv holds. Remade when the pins change.
PIPECAT       := .venv-pipecat
PIPECAT_STAMP := $(PIPECAT)/.installed-pipecat-$(HASH)

$(PIPECAT_STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(PIPECAT)
	$(PIPECAT)/bin/python -m pip install --quiet --upgrade pip
	$(PIPECAT)/bin/pip install --quiet torch==2.13.0
	$(PIPECAT)/bin/pip install --quiet -e ".[pipecat]" pytest==9.2.0
	rm -f $(PIPECAT)/.installed-pipecat-*
	touch $(PIPECAT_STAMP)

pipecat: $(PIPECAT_STAMP)

# SCOPE-RL (for benchmarks/ope.py only; it also pins gymnasium 1.0): its own environment, made by `make bench`.
SCOPE       := .venv-scope
SCOPE_STAMP := $(SCOPE)/.installed-scope-rl-0.2.1

$(SCOPE_STAMP):
	$(PYTHON) -m venv $(SCOPE)
	$(SCOPE)/bin/python -m pip install --quiet --upgrade pip
	$(SCOPE)/bin/pip install --quiet torch==2.13.0
	$(SCOPE)/bin/pip install --quiet scope-rl==0.2.1
	touch $(SCOPE_STAMP)

# espeak-ng speaks the real synthetic speech that the tests, the demo and the benchmarks analyse.
system-deps:
	@$(MAKE) --no-print-directory apt-deps TOOLS="espeak-ng:espeak-ng"

# What the tests run besides Python, as command:package. Debian's chromium: the real browser that the browser
# demo's test drives through Playwright (installed without browsers of its own; the test launches this one by
# its path). Debian's firefox-esr, driven through Marionette, with PulseAudio for the null sink its audio
# graph needs on a machine without a sound card. iproute2's ip: the Ray cluster test runs its two nodes in a
# network namespace whose only interface is loopback (Ray's servers bind every interface they see).
TEST_TOOLS := espeak-ng:espeak-ng chromium:chromium firefox-esr:firefox-esr pulseaudio:pulseaudio ip:iproute2

test-system-deps:
	@$(MAKE) --no-print-directory apt-deps TOOLS="$(TEST_TOOLS)"

# one apt-get for every missing command of TOOLS (two at once would wait on dpkg's lock)
apt-deps:
	@missing=$$(for tool in $(TOOLS); do command -v $${tool%%:*} >/dev/null 2>&1 || echo $${tool#*:}; done); \
	if [ -n "$$missing" ]; then \
		echo "installing" $$missing "(apt)"; \
		$(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq $$missing >/dev/null; fi

# Everything the tests need: the three environments and apt side by side (make -j4; installing is much
# unpacking, which overlaps well even on 2 cores).
test-deps:
	@$(MAKE) --no-print-directory -j4 $(STAMP) $(PEERS_STAMP) $(PIPECAT_STAMP) test-system-deps

# Where PYTHONDONTWRITEBYTECODE is set, no process caches what it compiles: each of the hundreds a test run
# or reproduce starts would compile the package again (0.45 s of CPU each). compileall writes it once (the
# imports still read a module's source when it is newer than its bytecode).
bytecode: | $(BIN)/python
	@$(BIN)/python -m compileall -q src tests benchmarks scripts examples >/dev/null

# the main job: the paper's experiment on a small simulated corpus, every figure (demo-output/index.html)
demo: $(RUN_STAMP) system-deps bytecode
	$(BIN)/backchannel reproduce --quick --out demo-output

# one pytest process per logical CPU (at most 4: each test may start processes of its own), a test file's tests
# in one process so that its module fixtures are built once (times: docs/performance.md)
PARALLEL := -n logical --maxprocesses=4 --dist loadfile

test: test-deps bytecode
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/pytest $(PARALLEL)

test-fast: test-deps bytecode
	$(BIN)/pytest $(PARALLEL) -m "not slow" -x -q

bench: $(STAMP) $(PEERS_STAMP) $(SCOPE_STAMP) $(PIPECAT_STAMP) bytecode
	@$(MAKE) --no-print-directory apt-deps TOOLS="espeak-ng:espeak-ng ip:iproute2"
	$(BIN)/python benchmarks/features.py
	$(BIN)/python benchmarks/corpus.py
	$(BIN)/python benchmarks/sim.py
	$(BIN)/python benchmarks/dataset.py
	$(BIN)/python benchmarks/learn.py
	$(BIN)/python benchmarks/learn_stacked.py
	$(BIN)/python benchmarks/learn_peer.py
	$(BIN)/python benchmarks/behavior.py
	$(BIN)/python benchmarks/ope.py
	$(BIN)/python benchmarks/agent.py
	$(BIN)/python benchmarks/websocket.py
	$(BIN)/python benchmarks/agent_kinds.py
	$(PIPECAT)/bin/python benchmarks/pipecat_processor.py
	$(BIN)/python benchmarks/livekit_adapter.py
	$(BIN)/python benchmarks/scale.py

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

typecheck: $(STAMP)
	$(BIN)/mypy

clean:
	rm -rf $(VENV) $(PEERS) $(PIPECAT) demo-output benchmarks/.cache .pytest_cache .mypy_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
