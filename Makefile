# gaphl: on a fresh machine `make reproduce` and `make test` are all a user types (both run `setup`).
#
#   make reproduce [PROFILE=auto|smoke|cpu|gpu|paper] [PUBLISH=1]
#                                                   all five stages (cached; auto = paper on GPU, else smoke);
#                                                   PUBLISH=1 also copies tables/figures into results/<profile>/
#                                                   (tracked files: without it the git tree stays clean)
#   make smoke                                      = make reproduce PROFILE=smoke
#   make stage STAGE=03 [PROFILE=...] [FORCE=1] [PUBLISH=1]   one stage (and whatever upstream it needs)
#   make status [PROFILE=...]                       cached / stale (what changed) / missing, per stage
#   make test | test-slow | lint | clean
#   make play POLICY=<deploy bundle> [TERRAIN=..] [RECORD=out.mp4]  drive an exported policy (keyboard) or record
#
# Using an existing interpreter instead of .venv (e.g. a GPU image with CUDA jax preinstalled and no
# network): `make reproduce PY=python3`; setup is then skipped and src/ is put on PYTHONPATH.

SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PROFILE ?= auto
STAGE ?=
FORCE ?=
PUBLISH ?=
# pytest-xdist workers for `make test` (0 = in-process). Files are distributed whole (--dist loadfile), so
# a module's session-scoped MJX fixtures compile once. The suite is dominated by one long test module (the
# smoke pipeline, ~10 min cold on 2 cores) that runs its stages as subprocesses; tests/conftest.py starts
# it first (and turns off xdist's reordering of files by test count), so 2 workers let the rest of the suite
# run beside it (measured: 11:34 and 12:05 from a fresh clone, cold, setup included; README, Development).
PYTEST_WORKERS ?= 2
PYTEST_DIST ?= loadfile
# extra pytest arguments, e.g. make test PYTEST_ARGS=tests/test_pipeline.py
PYTEST_ARGS ?=
STAMP := $(VENV)/.gaphl-setup-stamp

ifeq ($(origin PY),command line)
SETUP :=
export PYTHONPATH := $(CURDIR)/src$(if $(PYTHONPATH),:$(PYTHONPATH))
else
PY := $(VENV)/bin/python
SETUP := setup
endif

# Reuse a preinstalled jax (e.g. the GPU image's CUDA build) instead of pulling CPU jax from PyPI.
VENV_FLAGS ?= $(shell $(PYTHON) -c "import jax" >/dev/null 2>&1 && echo --system-site-packages)

.PHONY: setup test test-slow smoke reproduce stage status lint clean play

setup: $(STAMP)

# --no-compile: no bytecode for every installed file (68 s -> 40 s on the 2-core CPU); Python writes it for the
# modules a process imports, once.
$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; v = sys.version_info; sys.exit(0 if v >= (3, 11) else f"gaphl needs Python >= 3.11, but $(PYTHON) is {v.major}.{v.minor}; run: make setup PYTHON=python3.11")'
	@test -x $(VENV)/bin/python || { echo "creating $(VENV) with $$($(PYTHON) --version) $(VENV_FLAGS)"; $(PYTHON) -m venv $(VENV_FLAGS) $(VENV); }
	$(VENV)/bin/python -m pip install --no-compile -e ".[dev]"
	@touch $@

# pytest exit code 5 = no tests collected: not a failure for an empty selection.
test: $(SETUP)
	@$(PY) -m pytest -m "not slow" -n $(PYTEST_WORKERS) --dist $(PYTEST_DIST) -q $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "pytest: no tests collected (exit 5) -> ok"; rc=0; fi; exit $$rc

test-slow: $(SETUP)
	@$(PY) -m pytest -m slow -q $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "pytest: no slow tests collected (exit 5) -> ok"; rc=0; fi; exit $$rc

reproduce: $(SETUP)
	$(PY) -m gaphl.pipeline run --profile $(PROFILE) $(if $(PUBLISH),--publish)

smoke:
	$(MAKE) reproduce PROFILE=smoke

stage: $(SETUP)
	@test -n "$(STAGE)" || { echo "usage: make stage STAGE=NN [PROFILE=auto|smoke|cpu|gpu|paper] [FORCE=1] [PUBLISH=1]"; exit 2; }
	$(PY) -m gaphl.pipeline run --profile $(PROFILE) --stage $(STAGE) $(if $(FORCE),--force) $(if $(PUBLISH),--publish)

status: $(SETUP)
	$(PY) -m gaphl.pipeline status --profile $(PROFILE)

lint: $(SETUP)
	$(PY) -m ruff check .

# Removes caches and artifacts that no `latest` points to; the latest good artifacts are kept
# (remove those with `python -m gaphl.pipeline clean --profile P --all`).
clean:
	rm -rf .pytest_cache .ruff_cache build dist
	find src tests stages bench -name __pycache__ -type d -prune -exec rm -rf {} + 2>/dev/null || true
	@if [ -x "$(PY)" ] || command -v "$(PY)" >/dev/null; then \
	  for p in smoke cpu gpu paper; do $(PY) -m gaphl.pipeline clean --profile $$p; done; fi

# make play [POLICY=<deploy bundle>] [TERRAIN=flat|stairs|rough|...] [LEVEL=5] [RECORD=out.mp4 PLAY_SECONDS=5]
POLICY ?= artifacts/smoke/05_export_deploy/latest/deploy
play: $(SETUP)
	$(PY) -m gaphl.evaluation.play --policy $(POLICY) $(if $(TERRAIN),--terrain $(TERRAIN)) $(if $(LEVEL),--level $(LEVEL)) \
	  $(if $(RECORD),--record $(RECORD) --seconds $(or $(PLAY_SECONDS),5))
