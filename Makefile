# skycell: every install step lives here, so a fresh clone needs only `make run` / `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
ARGS   ?=

.PHONY: install run test bench lint format clean viewer-deps compose-test hosts-test

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and pinned: 2.13.0 is the CPU wheel these machines keep on disk; an unpinned
	# torch would pull a CUDA build of several GB.
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/skycell up --agents 8 $(ARGS)

test: $(STAMP) viewer-deps
	$(PY) -m pytest -n 2 -q $(ARGS)

# The hosts tests (tests/test_netns.py, tests/test_experiment_ray.py): the swarm across hosts
# and a two-node Ray cluster, each host a network namespace of its own (root and iproute2;
# they skip saying why elsewhere). A step of their own, as the compose test is, so that
# `make test` stays short: 5 min 20 s on 2 cores (fresh clone, 2026-12-22), one test at a time.
hosts-test: $(STAMP)
	SKYCELL_HOSTS_TEST=1 $(PY) -m pytest -n 0 -q -rs tests/test_netns.py tests/test_experiment_ray.py $(ARGS)

# The end-to-end compose test (tests/test_compose_e2e.py): builds the image with no registry
# (a Debian base from .ci/docker-base.sh, wheels from the host), runs `compose up` of the hub
# and 8 agents and its faults; needs a Docker engine (.ci/docker-engine.sh starts one).
compose-test: $(STAMP)
	SKYCELL_COMPOSE_TEST=1 $(PY) -m pytest -n 0 -q -rs tests/test_compose_e2e.py $(ARGS)

bench: $(STAMP)
	$(PY) -m skycell.tools.bench $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# Mesa's Vulkan drivers for the headless Rerun viewer (replay --screenshot); no-op when present.
viewer-deps:
	sh tools/viewer-deps.sh

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
