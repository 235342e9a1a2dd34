# The two commands: `make run` (the main job on the local default) and `make test` (the whole suite).
# Both create .venv in the repo root when it is missing and install the project into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.gacqd-installed
export GACQD_JAX_CACHE ?= $(CURDIR)/.cache/jax

.PHONY: run test install clean

install: $(STAMP)

$(STAMP): pyproject.toml requirements.lock
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet --constraint requirements.lock --editable ".[test]"
	@touch $@

run: $(STAMP)
	$(BIN)/gacqd evaluate --task ant_uni --batch-size 8 --episode-length 50 --seed 0

test: $(STAMP)
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) .cache
