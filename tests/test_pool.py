"""The evaluator pool on the session's real Ray: order, object references, worker kill, loopback only."""

from __future__ import annotations

import os
import signal
import threading
import time

import jax
import numpy as np
import psutil
import pytest
from sockets import assert_loopback_only

from evaluators.pool import EvaluatorPool, gather_transitions
from evaluators.rollout import EvaluatorConfig, build_evaluator, policy_keys

# Long enough episodes that a share takes a while on the CPU, so a kill lands mid-batch.
CONFIG = EvaluatorConfig("ant_uni", episode_length=1000)
B = 16


@pytest.fixture(scope="module")
def pool(ray_session):
    with EvaluatorPool(CONFIG, num_workers=2) as pool:
        pool.warmup(B)
        yield pool


@pytest.fixture(scope="module")
def genotypes():
    return np.asarray(build_evaluator(CONFIG).policy.init_genotypes(jax.random.PRNGKey(0), B))


def test_pool_matches_the_bare_rollout_in_order(pool, genotypes, ray_session):
    key = jax.random.PRNGKey(11)
    result = pool.evaluate(genotypes, key)
    assert result.shares == [8, 8]
    assert all(isinstance(ref, ray_session.ObjectRef) for ref in result.transitions)
    # Each worker's share is one compiled shape; evaluating the same shares bare gives the same numbers.
    bare = build_evaluator(CONFIG)
    keys = policy_keys(key, B)
    for lo, hi in ((0, 8), (8, 16)):
        evaluation, transitions = jax.device_get(bare(genotypes[lo:hi], keys[lo:hi]))
        np.testing.assert_array_equal(result.evaluation.fitness[lo:hi], evaluation.fitness)
        np.testing.assert_array_equal(result.evaluation.descriptors[lo:hi], evaluation.descriptors)
    gathered = gather_transitions(result)
    assert gathered.obs.shape == (B, CONFIG.episode_length + 1, bare.task.obs_size)
    np.testing.assert_array_equal(gathered.obs[8:], transitions.obs)


def _cpu_seconds(pid: int) -> float:
    times = psutil.Process(pid).cpu_times()
    return times.user + times.system


def test_killed_worker_is_restarted_and_its_share_rerun(ray_session, genotypes):
    """A pool of its own (the kill uses up one of its restarts): the worker is killed once its share is
    under way (it has spent a third of a clean share's CPU time on this batch), and the batch comes back
    as the clean one."""
    key = jax.random.PRNGKey(12)
    with EvaluatorPool(CONFIG, num_workers=2, cpus_per_worker=0, max_restarts=1) as pool:  # beside the module's
        pool.warmup(B)
        victim = pool.worker_pids()[0]
        before = _cpu_seconds(victim)
        clean = pool.evaluate(genotypes, key)
        share_cpu = _cpu_seconds(victim) - before
        clean_transitions = gather_transitions(clean)

        outcome = {}
        thread = threading.Thread(target=lambda: outcome.setdefault("result", pool.evaluate(genotypes, key)),
                                  daemon=True)
        start = _cpu_seconds(victim)
        thread.start()
        deadline = time.monotonic() + 120
        while _cpu_seconds(victim) - start < share_cpu / 3:  # the share is being computed
            assert thread.is_alive() and time.monotonic() < deadline, "the batch ended before the kill"
            time.sleep(0.01)
        os.kill(victim, signal.SIGKILL)
        thread.join(timeout=300)
        assert not thread.is_alive()

        result = outcome["result"]
        recovered = gather_transitions(result)
        assert pool.worker_pids()[0] != victim, "the killed worker was not replaced"
    np.testing.assert_array_equal(result.evaluation.fitness, clean.evaluation.fitness)
    np.testing.assert_array_equal(result.evaluation.descriptors, clean.evaluation.descriptors)
    for a, b in zip(recovered, clean_transitions):
        np.testing.assert_array_equal(a, b)


def test_pool_refuses_bad_batches_before_sending(pool):
    with pytest.raises(ValueError, match=f"shape \\[B, {pool.genotype_size}\\]"):
        pool.evaluate(np.zeros((4, 10), np.float32), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="float32"):
        pool.evaluate(np.zeros((4, pool.genotype_size)), jax.random.PRNGKey(0))


def test_local_mode_listens_on_loopback_only(pool):
    names = assert_loopback_only(psutil.Process())
    assert any("raylet" in n for n in names) and any("gcs_server" in n for n in names), names
