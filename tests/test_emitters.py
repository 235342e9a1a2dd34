"""The emitters: QDax's PGA-ME batch split, iso+line as its formula, a batch composed by slicing (GA, PG,
actor), all GA until the learner may vary, one greedy actor per learner state."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from learner import emitters
from learner.config import ActorCriticConfig, LearnerConfig
from learner.emitters import ACTOR, GA, PG, Emitters, Split, batch_split
from learner.gac import Learner


def test_the_split_is_qdaxs_and_the_actor_takes_a_pg_slot():
    assert batch_split(128, 0.5, True) == Split(64, 63, 1) and Split(64, 63, 1).parents == 2 * 64 + 63
    assert batch_split(128, 0.5, True, with_actor=False) == Split(64, 64, 0)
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
    learner = Learner(LearnerConfig(ActorCriticConfig(critic_hidden=(8, 8), policy_hidden=(4,)), pg_steps=2,
                                    batch_size=4, replay_capacity=16), 5, 2)
    state = learner.init(jax.random.PRNGKey(0))
    split = Split(3, 2, 1)
    chosen = Emitters(split, 0.0, 0.0, learner)  # no GA noise: a GA offspring is its first parent
    parents = jax.random.normal(jax.random.PRNGKey(1), (chosen.num_parents, learner.policy.genotype_size))
    ids = jnp.arange(100, 100 + chosen.num_parents, dtype=jnp.int32)
    ask = jax.jit(chosen.ask)
    return learner, state, chosen, parents, ids, ask


def test_a_batch_is_ga_then_pg_then_the_actor(composed):
    learner, state, chosen, parents, ids, ask = composed
    b = chosen.batch_size
    assert chosen.num_parents == 2 * b + 3
    out = ask(jax.random.PRNGKey(2), parents, ids, state, True, True)
    assert out.origins.tolist() == [GA] * 3 + [PG] * 2 + [ACTOR]
    np.testing.assert_array_equal(out.genotypes[:3], parents[:3])  # x = parents[:B], y = parents[B:2B]
    assert out.parents[:3].tolist() == [[100 + i, 100 + b + i] for i in range(3)]
    _, k_pg = jax.random.split(jax.random.PRNGKey(2))
    pg = learner.pg_offspring(state, parents[2 * b:], k_pg)  # the learner's slots vary the last parents
    np.testing.assert_allclose(out.genotypes[3:5], pg[:2], rtol=1e-5, atol=1e-6)
    assert out.parents[3:5].tolist() == [[100 + 2 * b, -1], [101 + 2 * b, -1]]
    np.testing.assert_array_equal(out.genotypes[5], learner.actor_genotype(state))
    assert out.parents[5].tolist() == [-1, -1]


def test_an_old_actor_gives_its_slot_to_pg_and_an_unready_learner_all_to_ga(composed):
    learner, state, chosen, parents, ids, ask = composed
    b = chosen.batch_size
    old = ask(jax.random.PRNGKey(2), parents, ids, state, True, False)
    assert old.origins.tolist() == [GA] * 3 + [PG] * 3 and old.parents[5].tolist() == [102 + 2 * b, -1]
    unready = ask(jax.random.PRNGKey(2), parents, ids, state, False, True)
    assert unready.origins.tolist() == [GA] * 6
    np.testing.assert_array_equal(unready.genotypes, parents[:b])
    with pytest.raises(ValueError, match="needs a learner"):
        Emitters(Split(3, 2, 1), 0.01, 0.1, None)
