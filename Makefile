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

# The main job: PGA-ME (TD3) on ant_uni, short episodes, a small batch and the original PGA-ME's G = 150
# (the preset's G = 5,000 is the paper's GPU budget): minutes on a 2-core CPU.
RUN_DIR ?= runs/make-run-$(shell date +%Y%m%d-%H%M%S)
run: $(STAMP)
	$(BIN)/gacqd run --preset pga-me-td3 --task ant_uni --generations 30 \
		--set task.episode_length=100 --set batch_size=32 --set learner.num_loops=150 --run-dir $(RUN_DIR)

# The linter (ruff, configured in pyproject.toml), then two pytest processes, a test file each at a time (a
# file's module fixtures stay in one process, each process has its own loopback Ray): compiling is mostly
# single-threaded, so the two cores both work.
# Files are handed out slowest first (tests/conftest.py), not by their number of tests.
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n 2 --dist loadfile --no-loadscope-reorder --durations=15

clean:
	rm -rf $(VENV) .cache
