"""The emitters: QDax's PGA-ME batch split, iso+line as its formula, a batch composed by slicing (GA, PG,
actor) from one selection, all GA until the learner may vary, random policies in generation 0."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from learner import emitters
from learner.config import ActorCriticConfig, LearnerConfig
from learner.emitters import ACTOR, GA, INIT, PG, Emitters, Split, batch_split
from learner.gac import Learner


def test_the_split_is_qdaxs_and_the_actor_takes_a_pg_slot():
    assert batch_split(128, 0.5, True) == Split(64, 63, 1) and Split(64, 63, 1).parents == 2 * 64 + 63
    assert batch_split(128, 0.0, False) == Split(128, 0, 0) and batch_split(5, 1.0, True) == Split(0, 4, 1)
    assert emitters.ga_only(8) == Split(8, 0, 0)


def test_iso_line_is_its_formula():
    key = jax.random.PRNGKey(3)
    x, y = jnp.ones((4, 6)), jnp.zeros((4, 6))
    got = emitters.iso_line(key, x, y, 0.01, 0.1)
    k_iso, k_line = jax.random.split(key)
    expected = x + 0.01 * jax.random.normal(k_iso, x.shape) + 0.1 * jax.random.normal(k_line, (4, 1)) * (y - x)
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    np.testing.assert_array_equal(emitters.iso_line(key, x, y, 0.0, 0.0), x)  # no noise: the first parent


@pytest.fixture(scope="module")
def composed():
    """Emitters over a small learner, and a selection of parents i at rank i of the draws (its ids 100 + i)."""
    learner = Learner(LearnerConfig(ActorCriticConfig(critic_hidden=(8, 8), policy_hidden=(4,)), pg_steps=2,
                                    minibatch_size=4, replay_capacity=16), 5, 2)
    state = learner.init(jax.random.PRNGKey(0))
    chosen = Emitters(learner.policy, Split(3, 2, 1), 0.0, 0.0, learner)  # no GA noise: a GA offspring is its x
    pool = jax.random.normal(jax.random.PRNGKey(1), (2 * chosen.batch_size, learner.policy.genotype_size))

    def select(n):  # the first n of the pool: parent i is pool[i]
        return pool[:n], jnp.arange(100, 100 + n, dtype=jnp.int32)

    keys = emitters.generation_keys(jax.random.PRNGKey(2), 5)
    ask = jax.jit(lambda state, first, ready: chosen.ask(keys, select, state, first, ready))
    return learner, state, chosen, pool, keys, ask


def test_a_batch_is_ga_then_pg_then_the_actor(composed):
    learner, state, chosen, pool, keys, ask = composed
    out = ask(state, False, True)
    assert out.origins.tolist() == [GA] * 3 + [PG] * 2 + [ACTOR]
    np.testing.assert_array_equal(out.genotypes[:3], pool[:3])  # x = parents[:n_ga], y = parents[n_ga:2 n_ga]
    assert out.parents[:3].tolist() == [[100 + i, 103 + i] for i in range(3)]
    pg = learner.pg_offspring(state, pool[6:8], keys.pg)  # then one parent per PG offspring
    np.testing.assert_allclose(out.genotypes[3:5], pg, rtol=1e-5, atol=1e-6)
    assert out.parents[3:5].tolist() == [[106, -1], [107, -1]]
    np.testing.assert_array_equal(out.genotypes[5], learner.actor_genotype(state))
    assert out.parents[5].tolist() == [-1, -1]


def test_an_unready_learner_gives_all_to_ga_and_generation_0_is_random(composed):
    learner, state, chosen, pool, keys, ask = composed
    b = chosen.batch_size
    unready = ask(state, False, False)
    assert unready.origins.tolist() == [GA] * b
    np.testing.assert_array_equal(unready.genotypes, pool[:b])  # 2 B parents: x = [:B], y = [B:2B]
    assert unready.parents.tolist() == [[100 + i, 100 + b + i] for i in range(b)]
    first = ask(state, True, True)
    assert first.origins.tolist() == [INIT] * b and first.parents.tolist() == [[-1, -1]] * b
    np.testing.assert_array_equal(first.genotypes, learner.policy.init_genotypes(keys.ga, b))  # the sync loop's
    with pytest.raises(ValueError, match="needs a learner"):
        Emitters(learner.policy, Split(3, 2, 1), 0.01, 0.1, None)
