"""Shared fixtures: one loopback-only Ray per session and the persistent JAX compilation cache."""

from __future__ import annotations

import os

import pytest
from hypothesis import settings

from learner.runtime.cluster import use_compilation_cache

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The suite compiles many small programs and runs each for a few steps, so it is built for fast compiles: XLA's
# backend optimization level 0 (test_run.py's runs: 325 s -> 250 s on a cold cache) and XLA:CPU's elemental
# emitters instead of its fusion emitters (an ant rollout's compile 6.0 s -> 3.2 s, test_tasks.py cold 184 s ->
# 136 s). Both compute the same operations, rounded differently at times (the observation tolerances of
# test_rollout.py say where that shows). Set before JAX is imported; every process the
# tests start (Ray's included) inherits them.
FAST_COMPILE = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
for flag in FAST_COMPILE:
    if flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()
CACHE_DIR = os.environ.setdefault("GACQD_JAX_CACHE", os.path.join(REPO, ".cache", "jax"))
use_compilation_cache(CACHE_DIR)  # before any test module imports JAX

# The same examples on every run and machine, so a failure seen in CI is seen again here.
settings.register_profile("derandomized", derandomize=True, print_blob=True)
settings.load_profile("derandomized")


# The files that take longest on a fresh clone first, so that make test's two processes (`-n 2 --dist loadfile
# --no-loadscope-reorder`, each taking the next file as it finishes one) end at about the same time.
SLOWEST_FIRST = ("test_run.py", "test_cluster.py", "test_resume.py", "test_tasks.py", "test_device.py",
                 "test_first_use.py", "test_rollout.py", "test_learner.py", "test_pool.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its order


@pytest.fixture(scope="session")
def ray_session():
    """The session's Ray (2 CPUs, 127.0.0.1 only); every test that needs Ray shares it."""
    import ray

    from learner.runtime.cluster import start_local_ray

    start_local_ray(num_cpus=2)
    yield ray
    ray.shutdown()
