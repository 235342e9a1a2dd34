"""Traced programs kept on disk (learner/runtime/programs.py): loaded instead of traced, with the traced bits."""

from __future__ import annotations

import contextlib
import logging
import os
import pickle

import jax
import jax.monitoring
import jax.numpy as jnp
import numpy as np

from evaluators.rollout import EvaluatorConfig, build_episode, build_evaluator, policy_keys
from learner.config import ActorCriticConfig, LearnerConfig
from learner.gac import Learner
from learner.replay import Batch
from learner.runtime import programs

CONFIG = EvaluatorConfig("ant_uni", episode_length=10, start_key=(0, 1))


@contextlib.contextmanager
def traced_functions():
    """The names of the functions JAX traces inside the block (a list filled as they are traced)."""
    names = []

    def listen(event, duration, **kwargs):
        if event == "/jax/core/compile/jaxpr_trace_duration":
            names.append(kwargs.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield names
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def episodes(genotypes, keys):
    """A rollout's results, built afresh (nothing kept in memory between calls)."""
    evaluation, transitions = jax.device_get(build_evaluator(CONFIG)(genotypes, keys))
    return evaluation, transitions.obs


def test_an_episode_traced_once_is_loaded_after_and_gives_the_traced_bits(monkeypatch, tmp_path):
    episode = build_episode(CONFIG)
    genotypes = np.asarray(episode.policy.init_genotypes(jax.random.PRNGKey(0), 8))  # test_run.py's B and T
    keys = policy_keys(jax.random.PRNGKey(1), 8)
    monkeypatch.delenv(programs.PROGRAMS_ENV, raising=False)
    plain = episodes(genotypes, keys)  # jax.jit as it is

    monkeypatch.setenv(programs.PROGRAMS_ENV, str(tmp_path))
    with traced_functions() as first:
        exported = episodes(genotypes, keys)
    files = sorted(os.listdir(tmp_path))
    assert len(files) == 1 and first.count("flat") == 1  # the rollout
    with traced_functions() as second:
        loaded = episodes(genotypes, keys)
    assert "flat" not in second and sorted(os.listdir(tmp_path)) == files  # none traced again, none written
    for got, want in zip(jax.tree.leaves(loaded), jax.tree.leaves(exported)):
        np.testing.assert_array_equal(got, want)  # the same program, traced or loaded
    for got, want in zip(jax.tree.leaves(loaded), jax.tree.leaves(plain)):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-5)  # jax.jit's, compiled as another module


def test_the_key_of_an_mjx_state_is_the_same_for_equal_states_of_other_objects():
    """MJX's node data print as addresses: two equal states (one unpickled from the other) key the same."""
    data, obs = jax.eval_shape(build_episode(CONFIG).start_state, jax.ShapeDtypeStruct((2,), jnp.uint32))
    tree = jax.tree.structure((data, obs))
    again = pickle.loads(pickle.dumps(tree))
    assert again == tree and repr(again) != repr(tree)
    assert programs._tree_key(again) == programs._tree_key(tree)
    assert programs._tree_key(jax.tree.structure((data, None))) != programs._tree_key(tree)


def test_an_unreadable_program_is_traced_again_and_rewritten(monkeypatch, tmp_path, caplog):
    def double(pair, scale):
        return {"sum": (pair[0] + pair[1]) * scale}

    monkeypatch.delenv(programs.PROGRAMS_ENV, raising=False)
    assert isinstance(programs.cached_jit(double, "double"), type(jax.jit(double)))  # no folder: jax.jit
    monkeypatch.setenv(programs.PROGRAMS_ENV, str(tmp_path))
    args = ((jnp.arange(3.0), jnp.ones(3)), jnp.float32(2.0))
    assert programs.cached_jit(double, "double")(*args)["sum"].tolist() == [2.0, 4.0, 6.0]
    (path,) = tmp_path.iterdir()
    path.write_bytes(path.read_bytes()[:100])  # torn
    with caplog.at_level(logging.WARNING, logger=programs.__name__):
        assert programs.cached_jit(double, "double")(*args)["sum"].tolist() == [2.0, 4.0, 6.0]
    assert "unreadable" in caplog.text and programs._read(path) is not None  # rewritten whole
    assert programs.cached_jit(double, "half of double")(*args)  # another identity: another file
    assert len(list(tmp_path.iterdir())) == 2


def test_a_loaded_program_donates_every_leaf_of_the_donated_arguments(monkeypatch, tmp_path):
    monkeypatch.setenv(programs.PROGRAMS_ENV, str(tmp_path))
    step = programs.cached_jit(lambda state, x: (state[0] + x, state[1] * x), "step", donate_argnums=(0,))
    state, x = (jnp.zeros(4), jnp.ones(4)), jnp.full(4, 2.0)
    new = step(state, x)
    assert [a.is_deleted() for a in state] == [True, True] and not x.is_deleted()
    assert [a.tolist() for a in new] == [[2.0] * 4, [2.0] * 4]


def test_a_program_that_cannot_be_exported_runs_as_jax_jit_would(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv(programs.PROGRAMS_ENV, str(tmp_path))
    on_host = programs.cached_jit(lambda x: jax.pure_callback(np.sin, jax.ShapeDtypeStruct(x.shape, x.dtype), x),
                                  "a host callback")  # jax.export refuses host callbacks
    with caplog.at_level(logging.WARNING, logger=programs.__name__):
        np.testing.assert_allclose(on_host(jnp.ones(2, jnp.float32)), np.sin([1.0, 1.0]), rtol=1e-6)
    assert "not exported" in caplog.text and not list(tmp_path.iterdir())


def test_a_learner_built_again_loads_its_programs_and_trains_to_the_same_bits(monkeypatch, tmp_path):
    """The learner's init, add, train (one per static step count) and vary, traced by the first Learner of a config
    and loaded by the next (as a restarted learner process does); jax.jit's update agrees within rounding."""
    monkeypatch.setenv(programs.PROGRAMS_ENV, str(tmp_path))
    config = LearnerConfig(ActorCriticConfig("sac", critic_hidden=(8, 8), policy_hidden=(5,)), num_loops=2,
                           pg_steps=2, minibatch_size=8, replay_capacity=64)
    rng = np.random.default_rng(0)
    batch = Batch(*(rng.normal(size=shape).astype(np.float32) for shape in ((32, 3), (32, 2), (32,), (32, 3), (32,))))

    def trained():
        learner = Learner(config, 3, 2)
        state = learner.add(learner.init(jax.random.PRNGKey(0)), batch, np.ones(32, bool))
        learner.compile(state, 4)
        state, metrics = learner.train(state)
        state, _ = learner.train(state, 3, critic_steps=1, actor_steps=0)  # another program; G at run time
        offspring = learner.vary(state, np.asarray(learner.policy.init_genotypes(jax.random.PRNGKey(1), 4)),
                                 jax.random.PRNGKey(2))
        return state, metrics, offspring

    with traced_functions() as first:
        traced = trained()
    assert first.count("flat") == 5 and len(os.listdir(tmp_path)) == 5  # init, add, 2 x train, vary
    with traced_functions() as second:
        loaded = trained()
    assert "flat" not in second and len(os.listdir(tmp_path)) == 5
    for got, want in zip(jax.tree.leaves(loaded), jax.tree.leaves(traced)):
        np.testing.assert_array_equal(got, want)
    monkeypatch.delenv(programs.PROGRAMS_ENV)
    plain = Learner(config, 3, 2)
    state = plain.add(plain.init(jax.random.PRNGKey(0)), batch, np.ones(32, bool))
    _, metrics = jax.jit(plain.update)(state)
    for name, value in metrics.items():
        np.testing.assert_allclose(traced[1][name], value, rtol=1e-5, atol=1e-6)
