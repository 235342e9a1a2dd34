"""Shared fixtures: one loopback-only Ray per session and the persistent JAX compilation cache."""

from __future__ import annotations

import os

import pytest
from hypothesis import settings

from services.run.runtime import use_compilation_cache

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE_DIR = os.environ.setdefault("GACQD_JAX_CACHE", os.path.join(REPO, ".cache", "jax"))
use_compilation_cache(CACHE_DIR)  # before any test module imports JAX

# The same examples on every run and machine, so a failure seen in CI is seen again here.
settings.register_profile("derandomized", derandomize=True, print_blob=True)
settings.load_profile("derandomized")


@pytest.fixture(scope="session")
def ray_session():
    """The session's Ray (2 CPUs, 127.0.0.1 only); every test that needs Ray shares it."""
    import ray

    from services.run.runtime import start_local_ray

    start_local_ray(num_cpus=2)
    yield ray
    ray.shutdown()
