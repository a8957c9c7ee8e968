# Two entry points (README): `make up` runs the embedded default, `make test` runs the tests.
# Both create .venv when it is missing.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU build of torch lies on this machine's disk; asking for it first keeps pip from pulling CUDA.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

.PHONY: venv up test lint bench compose-test multihost-test viewer-test
venv: $(STAMP)

up: $(STAMP)
	$(VENV)/bin/facefind up $(ARGS)

NODE_READER := tests/node/node_modules/.package-lock.json

# The independent MCAP reader (Foxglove's TypeScript library) that the tests compare against.
$(NODE_READER): tests/node/package-lock.json
	npm ci --prefix tests/node --ignore-scripts --no-audit --no-fund

test: $(STAMP) $(NODE_READER)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -q $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

# `docker compose up` on a real Docker engine (tests/compose_real/run.py; docs/compose.md). Needs a running
# dockerd (root) and debootstrap; Compose v2 is PyPI's compose-go, pinned here, in its own tool venv.
COMPOSE_GO_VERSION := 2.40.3
COMPOSE_VENV := .venv-compose
COMPOSE := $(COMPOSE_VENV)/bin/docker-compose
COMPOSE_STAMP := $(COMPOSE_VENV)/.compose-go-$(COMPOSE_GO_VERSION)

$(COMPOSE_STAMP):
	python3 -m venv $(COMPOSE_VENV)
	$(COMPOSE_VENV)/bin/pip install -q compose-go==$(COMPOSE_GO_VERSION)
	touch $(COMPOSE_STAMP)

compose-test: $(STAMP) $(NODE_READER) $(COMPOSE_STAMP)
	COMPOSE=$(COMPOSE) $(PY) tests/compose_real/run.py $(ARGS)

bench: $(STAMP)
	$(PY) bench/replay_env.py
	$(PY) bench/learner.py

# Three hosts in network namespaces: meshed routers, mutual TLS, partitions, host restarts (docs/multihost.md).
# Needs root for ip netns; elsewhere one "multihost-test: SKIPPED: ..." line and exit 0.
multihost-test: $(STAMP)
	$(PY) tests/multihost/run.py $(ARGS)

# The live view in a real browser: Foxglove Studio 1.48 (npm, cached in ~/.cache/facefind-viewer) in Debian's
# chromium, driven by Playwright (docs/liveview.md, "Tested in a browser"); one SKIPPED line where one is missing.
viewer-test: $(STAMP)
	$(PY) tests/viewer/run.py $(ARGS)
