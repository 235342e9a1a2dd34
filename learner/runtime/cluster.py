"""Starting or joining Ray (the embedded default binds every port to 127.0.0.1),
and JAX's persistent compilation cache, shared by the driver and every Ray worker of the run.

The cache is configured through JAX's own environment variables (`JAX_COMPILATION_CACHE_DIR`, ...),
which JAX reads when it is imported. `use_compilation_cache()` sets them in this process, and Ray
hands them to every actor of the job (the evaluators, the learner) through the job's runtime
environment, so the actors' modules need no cache code of their own.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import sys

LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
CACHE_ENV = "GACQD_JAX_CACHE"
PROGRAMS_ENV = "GACQD_TRACED_PROGRAMS"  # learner.runtime.programs reads it (spelled here: that one imports JAX)
CVT_CACHE_ENV = "GACQD_CVT_CACHE"  # archive_store.tessellation reads it (spelled here: this module imports nothing)
DEFAULT_CACHE_DIR = os.path.join(os.path.expanduser("~"), ".cache", "gacqd", "jax")


def compilation_cache_env(path: str | None = None) -> dict[str, str]:
    """JAX's cache settings as environment variables: programs that took >= 0.5 s to compile are kept in
    `path` (default: $GACQD_JAX_CACHE, else ~/.cache/gacqd/jax), the traced episode programs in its
    `traced/` folder (`learner.runtime.programs`: a process skips the seconds of tracing an MJX rollout) and the CVT
    centroids in its `cvt/` folder (`archive_store.tessellation`: a new archive skips the k-means).
    Keeping every compiled program makes a warm start faster and a cold one slower (tests/test_learner.py warm
    51 -> 37 s, test_tasks.py cold 195 -> 223 s on a 2-core CPU): 0.5 s keeps the programs that matter without
    writing the many small ones."""
    path = os.path.abspath(path or os.environ.get(CACHE_ENV) or DEFAULT_CACHE_DIR)
    return {"JAX_COMPILATION_CACHE_DIR": path, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0", PROGRAMS_ENV: os.path.join(path, "traced"),
            CVT_CACHE_ENV: os.path.join(path, "cvt")}


def use_compilation_cache(path: str | None = None) -> str:
    """Turn the persistent compilation cache on for this process and the Ray workers it starts; returns
    the cache directory. Best called before JAX is imported; if it already is, its config is updated."""
    env = compilation_cache_env(path)
    os.environ.update(env)
    if "jax" in sys.modules:
        import jax

        jax.config.update("jax_compilation_cache_dir", env["JAX_COMPILATION_CACHE_DIR"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return env["JAX_COMPILATION_CACHE_DIR"]


def _job_runtime_env() -> dict:
    """What every actor of this driver's job inherits: the compilation cache settings, when set."""
    return {"env_vars": {k: v for k, v in os.environ.items() if k.startswith(("JAX_COMPILATION_CACHE",
                                                                               "JAX_PERSISTENT_CACHE", PROGRAMS_ENV))}}


# Ray starts a generic worker process per CPU ahead of any task; this project's actors each run in a process of their
# own environment (`runtime_env`), so those would only idle (each ~0.5 s of CPU to start, and its memory).
NO_IDLE_WORKERS = {"prestart_worker_first_driver": False, "enable_worker_prestart": False}


def start_local_ray(num_cpus: int | None = None, num_gpus: int | None = None, log_to_driver: bool = True) -> None:
    """Start an embedded single-node Ray whose processes listen on loopback only, without a dashboard.

    With cluster mode off, Ray takes 127.0.0.1 as the node address, and its processes (which inherit the
    environment) bind there. Does nothing when this process already runs Ray.
    """
    os.environ[LOOPBACK_ENV] = "0"
    import ray
    from ray._private import ray_constants

    # Read once when Ray is imported; this process may have imported Ray before the variable was set.
    ray_constants.ENABLE_RAY_CLUSTER = False
    if ray.is_initialized():  # e.g. a test session's Ray, or a caller that started its own
        return
    with _daemons_in_their_own_session():
        ray.init(address="local", num_cpus=num_cpus, num_gpus=num_gpus, include_dashboard=False,
                 log_to_driver=log_to_driver, configure_logging=True, logging_level="warning",
                 runtime_env=_job_runtime_env(), _system_config=NO_IDLE_WORKERS)


@contextlib.contextmanager
def _daemons_in_their_own_session():
    """Start Ray's processes (its GCS server and raylet, and so the workers the raylet starts) in sessions of
    their own. A signal to the run's process group (`timeout`, Slurm, a container stop) then reaches the driver
    alone, which checkpoints through them and stops them; they still end with the driver (Ray's kernel fate
    sharing). Ray starts them through `ray._private.services.ConsolePopen`, a Popen: it is given
    `start_new_session` while `ray.init` runs (with Ray 2.61; another Ray without it is started as it is)."""
    from ray._private import services

    popen = getattr(services, "ConsolePopen", None)
    if popen is None:
        logging.getLogger("gacqd.run").warning("this Ray has no ConsolePopen: its processes share the run's process "
                                               "group, and a SIGTERM to the group stops them before a checkpoint")
        yield
        return
    services.ConsolePopen = functools.partial(popen, start_new_session=True)
    try:
        yield
    finally:
        services.ConsolePopen = popen


def connect_ray(address: str, log_to_driver: bool = True) -> None:
    """Join an existing Ray cluster at `address` (e.g. `ray://head:10001` or `head:6379`).

    A loopback head (`127.0.0.1:PORT`, as `deploy/local_cluster.sh` starts) is joined on loopback too.
    """
    if address.rpartition(":")[0].split("//")[-1] in ("127.0.0.1", "localhost"):
        os.environ[LOOPBACK_ENV] = "0"
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False
    import ray

    ray.init(address=address, log_to_driver=log_to_driver, logging_level="warning", runtime_env=_job_runtime_env())
