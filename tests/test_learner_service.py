"""The learner service as a Ray actor, fed by the evaluator pool's object references."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from evaluators.pool import EvaluatorPool
from evaluators.rollout import EvaluatorConfig
from learner.algorithm import ActorCriticConfig
from learner.gac import LearnerConfig
from learner.service import start_learner


@pytest.fixture(scope="module")
def pool(ray_session):
    with EvaluatorPool(EvaluatorConfig("ant_uni", episode_length=50), num_workers=1) as pool:
        yield pool


def test_learner_service_adds_trains_varies_and_restores(pool, ray_session):
    ray = ray_session
    config = LearnerConfig(ActorCriticConfig("td3", critic_hidden=(32, 32)), num_loops=5, pg_steps=3,
                           batch_size=32, replay_capacity=10_000)
    task = pool.evaluator.task
    learner = start_learner(config, task.obs_size, task.action_size, seed=0)
    genotypes = np.asarray(pool.evaluator.policy.init_genotypes(jax.random.PRNGKey(0), 8))
    result = pool.evaluate(genotypes, jax.random.PRNGKey(1))
    added = ray.get(learner.add.remote(result.transitions))  # object references, never fetched here
    valid_steps = sum(int(t.valid.sum()) for t in ray.get(result.transitions))
    assert added == valid_steps > 0

    metrics = ray.get(learner.train.remote())
    assert metrics["replay_size"] == valid_steps and np.isfinite(metrics["critic_loss"])
    offspring = ray.get(learner.vary.remote(genotypes, np.asarray(jax.random.PRNGKey(2))))
    assert offspring.shape == genotypes.shape and not np.allclose(offspring, genotypes)
    actor = ray.get(learner.actor.remote())
    assert actor.shape == (pool.genotype_size,) and actor.dtype == np.float32

    saved = ray.get(learner.state.remote())
    ray.get(learner.train.remote())
    assert not np.array_equal(ray.get(learner.actor.remote()), actor)
    ray.get(learner.restore.remote(saved))
    np.testing.assert_array_equal(ray.get(learner.actor.remote()), actor)
    without_replay = ray.get(learner.state.remote(include_replay=False))
    assert without_replay["state"].replay is None and without_replay["transitions_added"] == valid_steps
    with pytest.raises(ray.exceptions.RayTaskError, match="parents must be float32 of shape"):
        ray.get(learner.vary.remote(genotypes[:, :10], np.asarray(jax.random.PRNGKey(2))))
    ray.kill(learner)
