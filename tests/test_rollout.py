"""The batched rollout: fitness and descriptors by hand, masking after termination, determinism, errors."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evaluators.rollout import BatchEvaluator, EvaluatorConfig, Transitions, build_evaluator, policy_keys
from learner.config import PolicySpec
from learner.replay import batch_from_transitions

T = 12
B = 4

# Mixed episode lengths on the real walker2d_uni (healthy: torso z in (0.8, 2), pitch in (-1, 1)): policies
# `init_genotypes(PRNGKey(1), 48)[i] * scale` with the keys `policy_keys(PRNGKey(11), 48)[i]`, picked by
# exploring on this CPU. By hand their episodes end after 7 steps (the physics going on, healthy again at
# steps 36-43), 6 (healthy again at 22-26 and 46-50), 11 and 36 steps, and two last all 50. At each fall the
# last healthy and the first unhealthy state are >= ~0.03 from the bound, and the calm (scale 0.5) survivors
# stay within ~1e-3 of the step-by-step loop, so float rounding decides none of it. The picks were made with
# tanh hidden layers, which these policies keep (relu, the default, gives other episodes).
T_MIXED = 50
MIXED_PICKS = ((5, 2.0), (11, 4.0), (17, 2.0), (28, 0.5), (0, 0.5), (12, 0.5))


@pytest.fixture(scope="module")
def ant():
    evaluator = build_evaluator(EvaluatorConfig("ant_uni", episode_length=T))
    genotypes = np.asarray(evaluator.policy.init_genotypes(jax.random.PRNGKey(0), B))
    return evaluator, genotypes, policy_keys(jax.random.PRNGKey(7), B)


def mixed_walker_batch() -> tuple[BatchEvaluator, np.ndarray, np.ndarray]:
    """The walker2d_uni evaluator, and the MIXED_PICKS policies and keys (episodes of 6 to 50 steps)."""
    evaluator = build_evaluator(EvaluatorConfig("walker2d_uni", episode_length=T_MIXED,
                                                policy=PolicySpec(activation="tanh")))
    picks, scales = (np.array(x) for x in zip(*MIXED_PICKS))
    genotypes = np.asarray(evaluator.policy.init_genotypes(jax.random.PRNGKey(1), 48))[picks]
    genotypes = (genotypes * scales[:, None]).astype(np.float32)
    return evaluator, genotypes, policy_keys(jax.random.PRNGKey(11), 48)[picks]


@pytest.fixture(scope="module")
def mixed_walker():
    """walker2d_uni episodes that end at different steps mid-episode, one that recovers after its fall."""
    return mixed_walker_batch()


@functools.cache
def _jitted(evaluator: BatchEvaluator):
    """The task's reset and step and the policy's act, jitted once per evaluator (not once per episode)."""
    return jax.jit(evaluator.task.reset), jax.jit(evaluator.task.step), jax.jit(evaluator.policy.act)


def _episode_by_hand(evaluator: BatchEvaluator, genotype: np.ndarray, key, start_key=None) -> dict:
    """The rollout's episode, one jitted step at a time, with fitness and descriptor summed in numpy: the
    descriptor is the mean feet contact of the states the actions were taken in (s_0 ... s_L-1, QDax's
    `state_desc`), the fitness the sum of the steps' rewards. The start state is drawn from `start_key` if
    given, else from the first half of the episode's key.

    The physics goes on after a termination (as the rollout's scan does): `terminated` has the flag of every
    one of the T steps, so a robot that is healthy again after its fall shows.
    """
    task, policy = evaluator.task, evaluator.policy
    params = policy.unravel(jnp.asarray(genotype))
    reset_key = jax.random.split(key)[0] if start_key is None else jnp.asarray(start_key, jnp.uint32)
    reset, step, act = _jitted(evaluator)
    data = reset(reset_key)
    obs = task.observe(data)
    rewards, contacts, actions, observations, terminated = [], [], [], [np.asarray(obs)], []
    # Physics is chaotic: the step-by-step loop and the fused scan round differently, so episodes are
    # kept short (T) for the two to agree to a tolerance.
    for _ in range(evaluator.episode_length):
        action = act(params, obs)
        contact = np.asarray(task.feet_contact(data), np.float64)  # the state the action is taken in
        data, out = step(data, action)
        obs = out.obs
        terminated.append(bool(out.terminated))
        if not any(terminated[:-1]):  # a step of the episode: no termination before it
            actions.append(np.asarray(action))
            rewards.append(float(out.reward))
            contacts.append(contact)
            observations.append(np.asarray(obs))
    return {"fitness": sum(rewards), "descriptor": np.mean(contacts, axis=0), "steps": len(rewards),
            "obs": np.stack(observations), "actions": np.stack(actions), "rewards": np.array(rewards),
            "terminated": np.array(terminated)}


@pytest.mark.parametrize("which", ["ant", "mixed_walker"])
def test_fitness_descriptor_and_transitions_by_hand(which, request):
    evaluator, genotypes, keys = request.getfixturevalue(which)
    n_policies, horizon = len(genotypes), evaluator.episode_length
    evaluation, transitions = jax.device_get(evaluator(genotypes, keys))
    lengths, recovers = [], []
    for i in range(n_policies):
        ref = _episode_by_hand(evaluator, genotypes[i], keys[i])
        n = ref["steps"]
        lengths.append(n)
        # Healthy again at a later step: a mask recomputed per step instead of carried would reopen it.
        recovers.append(n < horizon and not ref["terminated"][n:].all())
        assert evaluation.episode_lengths[i] == n, f"episode {i}"
        np.testing.assert_allclose(evaluation.fitness[i], ref["fitness"], rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(evaluation.descriptors[i], ref["descriptor"], atol=1e-6)
        np.testing.assert_allclose(transitions.obs[i, : n + 1], ref["obs"], rtol=1e-2, atol=1e-2)
        np.testing.assert_allclose(transitions.actions[i, :n], ref["actions"], rtol=1e-2, atol=1e-2)
        np.testing.assert_allclose(transitions.rewards[i, :n], ref["rewards"], rtol=1e-2, atol=1e-2)
        np.testing.assert_array_equal(transitions.valid[i], np.arange(horizon) < n)
        # Padding after a termination is zero and is neither counted nor flagged.
        assert not transitions.rewards[i, n:].any() and not transitions.actions[i, n:].any()
        assert not transitions.obs[i, n + 1:].any()
        np.testing.assert_array_equal(transitions.terminations[i], (np.arange(horizon) == n - 1) & (n < horizon))
        np.testing.assert_array_equal(transitions.truncations[i], (np.arange(horizon) == horizon - 1) & (n == horizon))
    assert ((evaluation.descriptors >= 0) & (evaluation.descriptors <= 1)).all()
    if which == "mixed_walker":
        assert len(set(lengths)) >= 3, lengths
        assert min(lengths) < horizon / 2 and max(lengths) == horizon, lengths
        assert any(recovers), f"no episode is healthy again after its fall: {lengths}"


def test_transitions_layout_and_replay_rows(mixed_walker):
    evaluator, genotypes, keys = mixed_walker
    evaluation, tr = jax.device_get(evaluator(genotypes, keys))
    task, n, horizon = evaluator.task, len(genotypes), evaluator.episode_length
    assert tr.obs.shape == (n, horizon + 1, task.obs_size) and tr.obs.dtype == np.float32
    assert tr.actions.shape == (n, horizon, task.action_size) and np.abs(tr.actions).max() <= 1
    assert tr.rewards.shape == tr.valid.shape == tr.terminations.shape == tr.truncations.shape == (n, horizon)
    shapes = Transitions.shapes(n, horizon, task.obs_size, task.action_size)  # what a learner compiles ahead
    assert [(x.shape, x.dtype) for x in tr[:6]] == [(s.shape, s.dtype) for s in shapes[:6]] and shapes.qpos is None
    batch, valid = batch_from_transitions(tr)  # the rows the learner's replay buffer takes
    valid = np.asarray(valid)
    assert all(len(v) == n * horizon for v in batch) and valid.sum() == tr.valid.sum()
    b, t = np.nonzero(tr.valid)
    np.testing.assert_array_equal(np.asarray(batch.next_obs)[valid], tr.obs[b, t + 1])
    np.testing.assert_array_equal(np.asarray(batch.obs)[valid], tr.obs[b, t])
    np.testing.assert_array_equal(np.asarray(batch.actions)[valid], tr.actions[b, t])
    # One terminal transition per falling episode, its last valid row.
    terminal = np.asarray(batch.terminations)[valid]
    assert terminal.sum() == (evaluation.episode_lengths < horizon).sum() >= 1
    np.testing.assert_array_equal(terminal.astype(bool), tr.terminations[b, t])
    last = t == evaluation.episode_lengths[b] - 1
    np.testing.assert_array_equal(terminal.astype(bool), last & (evaluation.episode_lengths[b] < horizon))


def test_with_a_start_key_every_episode_starts_from_its_state(ant):
    """The paper's setting: one start state for every evaluation. The same policy under other episode keys
    (and in other slots) gives the same episode, to float rounding, and it is the one stepped by hand from the
    start key's state; without a start key each episode key draws its own start."""
    evaluator, genotypes, _ = ant
    start_key = (123, 456)
    fixed = BatchEvaluator(evaluator.episode, start_key=start_key)
    same = np.repeat(genotypes[:1], B, axis=0)
    keys = policy_keys(jax.random.PRNGKey(3), B)
    evaluation, transitions = jax.device_get(fixed(same, keys))
    np.testing.assert_allclose(evaluation.fitness, evaluation.fitness[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(evaluation.descriptors, evaluation.descriptors[:1].repeat(B, 0), atol=1e-6)
    np.testing.assert_allclose(transitions.obs[:, 0], transitions.obs[:1, 0].repeat(B, 0), atol=1e-6)
    ref = _episode_by_hand(evaluator, genotypes[0], keys[2], start_key=start_key)
    np.testing.assert_allclose(evaluation.fitness[2], ref["fitness"], rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(evaluation.descriptors[2], ref["descriptor"], atol=1e-6)
    random_starts, _ = jax.device_get(evaluator(same, keys))
    assert len(set(np.round(random_starts.fitness, 3))) == B  # each key its own start
    with pytest.raises(ValueError, match="start_key must be 2 unsigned 32-bit integers"):
        EvaluatorConfig("ant_uni", start_key=(1, -2))


def test_same_key_same_result_and_keys_matter(ant):
    evaluator, genotypes, _ = ant
    a = evaluator.evaluate(genotypes, jax.random.PRNGKey(1))
    b = evaluator.evaluate(genotypes, jax.random.PRNGKey(1))
    c = evaluator.evaluate(genotypes, jax.random.PRNGKey(2))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0].fitness, c[0].fitness)


def test_result_of_a_policy_does_not_depend_on_its_batch(ant):
    """Per-policy keys make a share of a batch evaluate exactly as inside the whole batch."""
    evaluator, genotypes, _ = ant
    keys = policy_keys(jax.random.PRNGKey(5), B)
    whole, _ = jax.device_get(evaluator(genotypes, keys))
    half, _ = jax.device_get(evaluator(genotypes[2:], keys[2:]))
    np.testing.assert_allclose(half.fitness, whole.fitness[2:], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(half.descriptors, whole.descriptors[2:], atol=1e-6)


def test_stochastic_gaussian_policies_vary_with_the_key():
    evaluator = build_evaluator(EvaluatorConfig("halfcheetah_uni", episode_length=10,
                                                policy=PolicySpec(head="gaussian"), stochastic=True))
    genotypes = np.asarray(evaluator.policy.init_genotypes(jax.random.PRNGKey(0), 2))
    genotypes = np.concatenate([genotypes, genotypes])  # the same policy twice, with different keys
    _, transitions = evaluator.evaluate(genotypes, jax.random.PRNGKey(0))
    assert not np.allclose(transitions.actions[0], transitions.actions[2])


@pytest.mark.parametrize("genotypes, message", [
    (np.zeros((4, 6472), np.float64), "float32 of shape \\[B, 6472\\].*got dtype float64"),
    (np.zeros((4, 6471), np.float32), "shape \\[B, 6472\\].*got \\[4, 6471\\]"),
    (np.zeros((6472,), np.float32), "shape \\[B, 6472\\].*got \\[6472\\]"),
    (np.zeros((0, 6472), np.float32), "shape \\[B, 6472\\].*got \\[0, 6472\\]"),
    ([[0.0] * 6472], "float32 of shape \\[B, 6472\\]"),
])
def test_bad_genotypes_are_refused_with_the_expected_length(ant, genotypes, message):
    evaluator, _, _ = ant
    with pytest.raises(ValueError, match=message):
        evaluator(genotypes, policy_keys(jax.random.PRNGKey(0), 4))


def test_bad_keys_and_configs_are_refused(ant):
    evaluator, genotypes, _ = ant
    with pytest.raises(ValueError, match="keys must be uint32 of shape \\[4, 2\\]"):
        evaluator(genotypes, np.zeros((3, 2), np.uint32))
    with pytest.raises(ValueError, match="task must be one of"):
        EvaluatorConfig("ant")
    with pytest.raises(ValueError, match="episode_length must be >= 1"):
        EvaluatorConfig("ant_uni", episode_length=0)


def test_unrolled_substeps_give_the_same_episodes(ant):
    """The GPU default fuses an env step's physics sub-steps into one loop iteration: same numbers."""
    evaluator, genotypes, _ = ant
    unrolled = build_evaluator(EvaluatorConfig("ant_uni", episode_length=T, substep_unroll=5))
    keys = policy_keys(jax.random.PRNGKey(9), B)
    a, ta = jax.device_get(evaluator(genotypes, keys))
    b, tb = jax.device_get(unrolled(genotypes, keys))
    np.testing.assert_allclose(b.fitness, a.fitness, rtol=1e-3, atol=1e-3)
    # joint velocities amplify rounding: under the suite's compile flags one observation of 1,404 differs by
    # 2.5e-3 (an episode off by a sub-step differs by far more)
    np.testing.assert_allclose(tb.obs, ta.obs, rtol=1e-3, atol=5e-3)
