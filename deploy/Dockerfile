# syntax=docker/dockerfile:1
#
# GAC-QD image: the `gacqd` package, Ray 2.61 (with the dashboard and job server) and JAX, for a
# laptop, the Ray cluster launcher and KubeRay alike. Build from the repository root:
#
#   docker build -f deploy/Dockerfile -t gacqd:cpu .                                   # CPU only
#   docker build -f deploy/Dockerfile --build-arg ACCELERATOR=cuda12 -t gacqd:cuda12 .  # NVIDIA GPUs
#
# ACCELERATOR=cuda12 adds `jax[cuda12]` at the locked jax version: the CUDA and cuDNN libraries
# come as pip wheels, so the base image stays python:3.11-slim and a GPU host needs only the
# NVIDIA driver and the NVIDIA container toolkit (`docker run --gpus all ...`).
#
# Only the paths copied below are read from the build context (BuildKit sends nothing else), so
# .venv, .git, runs/ and .cache/ never enter the image even without a .dockerignore.
#
#   docker run --rm gacqd:cpu tasks
#   docker run --rm -v "$PWD/runs:/data/runs" -v gacqd-cache:/cache gacqd:cpu \
#       run --preset pga-me-td3 --task ant_uni --generations 30 \
#       --set task.episode_length=100 --set batch_size=32 --run-dir /data/runs/first
#
# The entrypoint runs `gacqd ARGS`, or ARGS itself when its first word is another program
# (`bash`, `ray`, `python`): the Ray cluster launcher starts containers as `docker run ... bash`
# and KubeRay runs `ray start` in them.

ARG PYTHON_VERSION=3.11
FROM python:${PYTHON_VERSION}-slim-bookworm

# cpu or cuda12
ARG ACCELERATOR=cpu

# rsync and openssh-client: the Ray cluster launcher syncs files into the container with rsync and
# the head's autoscaler reaches worker nodes over SSH; tmux: `ray exec --tmux` runs its tmux in the
# container. wget: KubeRay's default health probes. tini: a real init as PID 1, so Ray's processes
# are reaped and signals reach `gacqd`.
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates openssh-client rsync tini tmux wget \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    GACQD_JAX_CACHE=/cache/jax \
    XLA_PYTHON_CLIENT_PREALLOCATE=false

WORKDIR /opt/gacqd
COPY pyproject.toml requirements.lock README.md ./
COPY archive_store/ archive_store/
COPY services/ services/
COPY learner/ learner/
COPY evaluators/ evaluators/
COPY deploy/ deploy/

# gacqd and its dependencies at the lock's versions (jax[cuda12]: the CUDA plugin of the locked jax).
# Then ray[default] on the locked ray: the dashboard and job server (`ray job submit`, KubeRay
# RayJob, the health probes). Those extras are not in the lock, so they go in without it: pip may
# move the locked opentelemetry-api to the version opentelemetry-sdk needs, nothing else.
RUN --mount=type=cache,target=/root/.cache/pip \
    set -eux; \
    case "$ACCELERATOR" in \
      cpu) extra="" ;; \
      cuda12) extra="jax[cuda12]" ;; \
      *) echo "ACCELERATOR must be cpu or cuda12, not $ACCELERATOR" >&2; exit 1 ;; \
    esac; \
    python -m pip install --upgrade "pip>=24"; \
    python -m pip install --constraint requirements.lock . $extra; \
    python -m pip install "ray[default]==$(sed -n 's/^ray==//p' requirements.lock)"; \
    install -m 0755 deploy/docker-entrypoint.sh /usr/local/bin/docker-entrypoint.sh; \
    mkdir -p /data /cache/jax; \
    gacqd tasks >/dev/null; \
    python -c "import jax, mujoco, ray; print('jax', jax.__version__, 'mujoco', mujoco.__version__, 'ray', ray.__version__)"

WORKDIR /data
ENTRYPOINT ["/usr/bin/tini", "--", "/usr/local/bin/docker-entrypoint.sh"]
CMD ["--help"]
