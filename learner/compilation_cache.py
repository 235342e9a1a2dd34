"""The persistent JAX compilation cache shared by every process of a run (driver, workers, learner)."""

from __future__ import annotations

import os

import jax

DEFAULT_CACHE_DIR = os.path.join(os.path.expanduser("~"), ".cache", "gacqd", "jax")


def enable_compilation_cache(path: str | None = None) -> str:
    """Cache compiled XLA programs on disk at `path` (default: $GACQD_JAX_CACHE or ~/.cache/gacqd/jax)."""
    path = os.path.abspath(path or os.environ.get("GACQD_JAX_CACHE") or DEFAULT_CACHE_DIR)
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
