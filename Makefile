# The two commands: `make run` (the main job on the local default) and `make test` (the whole suite).
# Both create .venv in the repo root when it is missing and install the project into it.
# GPU=cuda12 or GPU=cuda13 (`make run GPU=cuda12`) adds the locked jax's CUDA plugin, with its CUDA and cuDNN
# wheels, to the same .venv: NVIDIA's driver is all the machine needs. `make test` stays on the CPU.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.gacqd-installed
GPU ?=
export GACQD_JAX_CACHE ?= $(CURDIR)/.cache/jax

ifneq ($(filter-out cuda12 cuda13,$(GPU)),)
$(error GPU must be cuda12 or cuda13 (the CUDA major version your NVIDIA driver supports: nvidia-smi's "CUDA Version"), not '$(GPU)')
endif
JAX_VERSION := $(shell sed -n 's/^jax==//p' requirements.lock)
GPU_STAMP := $(if $(GPU),$(VENV)/.gacqd-$(GPU))

.PHONY: run test install clean

install: $(STAMP) $(GPU_STAMP)

$(STAMP): pyproject.toml requirements.lock
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet --constraint requirements.lock --editable ".[test]"
	@touch $@

$(VENV)/.gacqd-cuda%: $(STAMP)
	$(BIN)/python -m pip install --quiet --constraint requirements.lock "jax[cuda$*]==$(JAX_VERSION)"
	@touch $@

# The main job: PGA-ME (TD3) on ant_uni, short episodes, a small batch and the original PGA-ME's G = 150
# (the preset's G = 5,000 is the paper's GPU budget): minutes on a 2-core CPU.
RUN_DIR ?= runs/make-run-$(shell date +%Y%m%d-%H%M%S)
run: $(STAMP) $(GPU_STAMP)
	@if [ -z "$(GPU)" ] && [ -n "$$(ls /proc/driver/nvidia/gpus 2>/dev/null)" ]; then \
		echo "note: this machine has an NVIDIA GPU; \`make run GPU=cuda12\` (or cuda13) installs jax's CUDA plugin and runs on it"; fi
	$(BIN)/gacqd run --preset pga-me-td3 --task ant_uni --generations 30 \
		--set task.episode_length=100 --set batch_size=32 --set learner.num_loops=150 --run-dir $(RUN_DIR)

# The linter (ruff, configured in pyproject.toml), then two pytest processes, a test file each at a time (a
# file's module fixtures stay in one process, each process has its own loopback Ray): compiling is mostly
# single-threaded, so the two cores both work. On the CPU (JAX_PLATFORMS), whatever the .venv holds.
# Files are handed out slowest first (tests/conftest.py), not by their number of tests.
test: $(STAMP)
	$(BIN)/ruff check .
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -n 2 --dist loadfile --no-loadscope-reorder --durations=15

clean:
	rm -rf $(VENV) .cache
