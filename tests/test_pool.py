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


def test_killed_worker_is_restarted_and_its_share_rerun(pool, genotypes):
    key = jax.random.PRNGKey(12)
    start = time.perf_counter()
    clean = pool.evaluate(genotypes, key)
    clean_seconds = time.perf_counter() - start
    clean_transitions = gather_transitions(clean)

    victim = pool.worker_pids()[0]
    outcome = {}
    thread = threading.Thread(target=lambda: outcome.setdefault("result", pool.evaluate(genotypes, key)))
    thread.start()
    time.sleep(clean_seconds * 0.3)  # the batch is in flight
    os.kill(victim, signal.SIGKILL)
    thread.join(timeout=300)
    assert not thread.is_alive()

    result = outcome["result"]
    assert pool.worker_pids()[0] != victim, "the killed worker was not replaced"
    np.testing.assert_array_equal(result.evaluation.fitness, clean.evaluation.fitness)
    np.testing.assert_array_equal(result.evaluation.descriptors, clean.evaluation.descriptors)
    recovered = gather_transitions(result)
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
