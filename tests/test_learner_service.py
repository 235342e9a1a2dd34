"""The learner service as a Ray actor, fed by the evaluator pool's object references: the same numbers as
the learner it wraps, run here on the same transitions."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from evaluators.pool import EvaluatorPool, gather_transitions
from evaluators.rollout import EvaluatorConfig
from learner.config import ActorCriticConfig, LearnerConfig
from learner.gac import Learner
from learner.replay import batch_from_transitions
from learner.service import start_learner

CONFIG = LearnerConfig(ActorCriticConfig("td3", critic_hidden=(32, 32)), num_loops=5, pg_steps=3, minibatch_size=32,
                       replay_capacity=10_000)


@pytest.fixture(scope="module")
def pool(ray_session):
    with EvaluatorPool(EvaluatorConfig("ant_uni", episode_length=50), num_workers=1) as pool:
        yield pool


def _assert_trees_equal(a, b) -> None:
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_learner_service_is_the_learner_behind_ray(pool, ray_session):
    ray = ray_session
    task = pool.config.task_spec
    service = start_learner(CONFIG, task.obs_size, task.action_size, seed=0)
    try:
        local = Learner(CONFIG, task.obs_size, task.action_size)  # the same learner, seed and inputs, here
        state = local.init(jax.random.PRNGKey(0))
        genotypes = np.asarray(pool.policy.init_genotypes(jax.random.PRNGKey(0), 8))
        result = pool.evaluate(genotypes, jax.random.PRNGKey(1))
        # object references, never fetched by the caller
        added = ray.get(service.add_episodes.remote(result.transitions))
        batch, valid = batch_from_transitions(gather_transitions(result))
        state = local.add(state, batch, valid)
        assert added == int(np.sum(valid)) == int(state.replay.size) > 8

        metrics = ray.get(service.train.remote())
        state, expected = local.train(state)
        assert metrics["replay_size"] == added and metrics["critic_steps"] == 5 * 2
        for name, value in jax.device_get(expected).items():
            assert metrics[name] == pytest.approx(float(value), rel=1e-6, abs=1e-9), name
        key = np.asarray(jax.random.PRNGKey(2))
        np.testing.assert_allclose(ray.get(service.vary.remote(genotypes, key)), local.vary(state, genotypes, key),
                                   rtol=1e-5, atol=1e-6)
        actor = ray.get(service.actor.remote())
        assert actor.dtype == np.float32
        np.testing.assert_allclose(actor, local.actor_genotype(state), rtol=1e-5, atol=1e-6)

        saved = ray.get(service.state.remote(replay_rows=added))  # what a checkpoint saves, as host arrays
        assert saved["state"].replay is None and saved["transitions_added"] == added
        for rows, taken in zip(saved["replay_rows"], batch):  # the rows it took, in their order
            np.testing.assert_array_equal(rows, np.asarray(taken)[np.asarray(valid)])
        ray.get(service.train.remote())
        assert not np.array_equal(ray.get(service.actor.remote()), actor)
        ray.get(service.restore.remote(saved))  # without a replay: its own is kept
        _assert_trees_equal(ray.get(service.state.remote())["state"], saved["state"])
        assert ray.get(service.actor.remote()).tobytes() == actor.tobytes()
        with pytest.raises(ray.exceptions.RayTaskError, match="parents must be float32 of shape"):
            ray.get(service.vary.remote(genotypes[:, :10], key))
    finally:
        ray.kill(service)
