"""CrossQ (learner/crossq.py): batch renormalization against numbers worked by hand (evaluation mode, the
warm-up's batch normalization, the renormalised correction and its clipping, the running statistics), the
critic loss without target networks, the joint forward pass sharing one set of statistics, PG variation
through the critic in evaluation mode, the critic's and the actor's updates against a numpy CrossQ (losses,
gradients, Adam's moments); and the registry a module joins (docs/extending.md). `tests/crossq_mutants.py`
applies 17 breakages of the module, each of which one of these tests fails on."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from learner.config import ALGORITHMS, ActorCriticConfig, BatchRenormConfig, CrossQConfig, LearnerConfig
from learner.crossq import BatchRenorm
from learner.gac import MODULES, Learner, make_actor_critic
from learner.replay import Batch

OBS, ACT = 3, 2
EPS = 1e-3  # BatchRenormConfig's epsilon
X = jnp.array([[0.0], [20.0]])  # one feature: batch mean 10, biased batch variance 100


def _layer(warmup_steps: int):
    layer = BatchRenorm(BatchRenormConfig(warmup_steps=warmup_steps))
    return layer, layer.init(jax.random.PRNGKey(0), X, train=False)


def test_batch_renorm_by_hand_in_both_modes_through_its_warm_up():
    layer, variables = _layer(warmup_steps=1)
    params = {"scale": jnp.array([2.0]), "bias": jnp.array([1.0])}
    # evaluation mode: the running statistics (a fresh layer's mean 0, variance 1), then scale and bias
    np.testing.assert_allclose(layer.apply({**variables, "params": params}, X, train=False),
                               [[1.0], [2.0 * 20.0 / np.sqrt(1 + EPS) + 1.0]], rtol=1e-6)

    # training call 1, within the warm-up: batch normalization (r = 1, d = 0)
    y, updated = layer.apply(variables, X, train=True, mutable=["batch_stats"])
    sigma_b = np.sqrt(100.0 + EPS)
    np.testing.assert_allclose(y, [[-10.0 / sigma_b], [10.0 / sigma_b]], rtol=1e-6)
    stats = updated["batch_stats"]  # mean 0.99 * 0 + 0.01 * 10, variance 0.99 * 1 + 0.01 * 100
    np.testing.assert_allclose(stats["mean"], [0.1], rtol=1e-6)
    np.testing.assert_allclose(stats["var"], [1.99], rtol=1e-6)
    assert int(stats["steps"]) == 1

    # training call 2, warmed up: r = sigma_b / sqrt(1.99 + eps) = 7.09 and d = (10 - 0.1) / sqrt(1.991) = 7.02,
    # clipped to r_max = 3 and d_max = 5
    y, updated = layer.apply({**variables, "batch_stats": stats}, X, train=True, mutable=["batch_stats"])
    np.testing.assert_allclose(y, [[5.0 - 30.0 / sigma_b], [5.0 + 30.0 / sigma_b]], rtol=1e-6)
    np.testing.assert_allclose(updated["batch_stats"]["mean"], [0.99 * 0.1 + 0.1], rtol=1e-6)
    assert int(updated["batch_stats"]["steps"]) == 2

    # unclipped (r = sqrt(0.251 / 1.001) = 0.50, d = 1 / sqrt(1.001)), renormalization gives the running
    # statistics' normalization: (x - 1) / sigma_b * r + d = x / sqrt(1.001)
    near = jnp.array([[0.5], [1.5]])
    warm, fresh = _layer(warmup_steps=0)
    np.testing.assert_allclose(warm.apply(fresh, near, train=True, mutable=["batch_stats"])[0],
                               [[0.5 / np.sqrt(1 + EPS)], [1.5 / np.sqrt(1 + EPS)]], rtol=1e-5)


def _crossq(**changes) -> tuple:
    config = ActorCriticConfig(algorithm="crossq", critic_hidden=(4,), policy_hidden=(5,), **changes)
    ac = make_actor_critic(config, OBS, ACT)
    return config, ac, ac.init(jax.random.PRNGKey(0))


def _batch(n: int, seed: int = 0, rewards=None, terminations=None) -> Batch:
    rng = np.random.default_rng(seed)
    return Batch(jnp.asarray(rng.normal(size=(n, OBS)), jnp.float32),
                 jnp.asarray(rng.uniform(-1, 1, (n, ACT)), jnp.float32),
                 jnp.asarray(rng.normal(size=n) if rewards is None else rewards, jnp.float32),
                 jnp.asarray(rng.normal(size=(n, OBS)), jnp.float32),
                 jnp.asarray(np.zeros(n) if terminations is None else terminations, jnp.float32))


def test_the_critic_loss_reads_the_live_critics_with_no_target_network():
    """Each critic's output is made its last bias (last kernel, last BRN scale and bias zero: no other
    parameter has a gradient), 1 and 2. With r = (1, 0), done = (0, 1), gamma = 0.99:
    y = r + gamma (1 - done) min(b) = (1.99, 0), L = 1/2 sum_i mean (b_i - y)^2 = 1.49505, and the gradient of
    b_i is mean(b_i - y) (y held fixed). Adam's first step (lr 0.1) moves each bias by -0.1; the second loss
    and step read the moved biases themselves: a target network would still hold about 1 and 2."""
    config, ac, state = _crossq(critic_lr=0.1)
    net = state.critic["VmapRenormCriticMLP_0"]
    net = {**net, "Dense_1": {"kernel": jnp.zeros_like(net["Dense_1"]["kernel"]), "bias": jnp.array([[1.0], [2.0]])},
           "BatchRenorm_1": jax.tree.map(jnp.zeros_like, net["BatchRenorm_1"])}
    state = state.replace(critic={"VmapRenormCriticMLP_0": net})
    assert not [f.name for f in dataclasses.fields(state) if "target" in f.name]
    batch = _batch(2, rewards=[1.0, 0.0], terminations=[0.0, 1.0])
    r, not_done, gamma, lr = np.array([1.0, 0.0]), np.array([1.0, 0.0]), 0.99, 0.1
    b1, b2, adam_eps = config.crossq.adam_b1, config.crossq.adam_b2, 1e-8

    def by_hand(b):  # (loss, gradient of the biases)
        y = r + gamma * not_done * b.min()
        return 0.5 * sum(np.mean((q - y) ** 2) for q in b), np.array([np.mean(q - y) for q in b])

    bias = np.array([1.0, 2.0])
    loss, g1 = by_hand(bias)
    assert loss == pytest.approx(1.49505)
    state, metrics = ac.update_critic(state, batch, jax.random.PRNGKey(1))
    assert float(metrics["critic_loss"]) == pytest.approx(loss, rel=1e-5)
    bias = bias - lr * np.sign(g1)  # Adam's first step
    np.testing.assert_allclose(state.critic["VmapRenormCriticMLP_0"]["Dense_1"]["bias"][:, 0], bias, rtol=1e-5)

    loss, g2 = by_hand(bias)
    state, metrics = ac.update_critic(state, batch, jax.random.PRNGKey(2))
    assert float(metrics["critic_loss"]) == pytest.approx(loss, rel=1e-5)
    m = (b1 * (1 - b1) * g1 + (1 - b1) * g2) / (1 - b1**2)
    v = (b2 * (1 - b2) * g1**2 + (1 - b2) * g2**2) / (1 - b2**2)
    np.testing.assert_allclose(state.critic["VmapRenormCriticMLP_0"]["Dense_1"]["bias"][:, 0],
                               bias - lr * m / (np.sqrt(v) + adam_eps), rtol=1e-5)
    for name in ("Dense_0", "BatchRenorm_0", "BatchRenorm_1"):  # no gradient reached them
        np.testing.assert_array_equal(state.critic["VmapRenormCriticMLP_0"][name]["bias"], net[name]["bias"])


def test_one_joint_forward_pass_of_both_state_action_pairs_shares_their_statistics():
    """After one critic update the input layer's running statistics moved towards the mean and variance of
    the 2N rows [s, a] and [s', pi(s')] together, and each critic's layers counted one training call."""
    _, ac, state = _crossq(policy_noise=0.0)
    batch = _batch(4)
    next_actions = np.asarray(ac.policy.act(state.actor, batch.next_obs))
    rows = np.concatenate([np.concatenate([batch.obs, batch.actions], 1),
                           np.concatenate([batch.next_obs, next_actions], 1)])
    updated, _ = ac.update_critic(state, batch, jax.random.PRNGKey(1))
    stats = updated.critic_stats["VmapRenormCriticMLP_0"]
    for critic in range(2):
        np.testing.assert_allclose(stats["BatchRenorm_0"]["mean"][critic], 0.01 * rows.mean(0), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(stats["BatchRenorm_0"]["var"][critic], 0.99 + 0.01 * rows.var(0), rtol=1e-5)
    assert all(np.array_equal(layer["steps"], [1, 1]) for layer in stats.values())
    half = np.concatenate([batch.obs, batch.actions], 1)  # what a pass of [s, a] alone would have seen
    assert np.abs(0.01 * half.mean(0) - stats["BatchRenorm_0"]["mean"][0]).max() > 1e-4


def test_pg_variation_reads_the_critic_in_evaluation_mode():
    """The actor's and PG variation's loss uses the running statistics: each row's term is its own, so the
    loss of a batch is the mean of its rows' losses (batch statistics would tie the rows together), and a
    learner's vary() moves its parents."""
    _, ac, state = _crossq(crossq=CrossQConfig(renorm=BatchRenormConfig(warmup_steps=0)))
    for seed in range(3):  # running statistics away from their start, the renormalization on
        state, _ = ac.update_critic(state, _batch(8, seed), jax.random.PRNGKey(seed))
    batch = _batch(6, seed=7)
    whole = float(ac.pg_loss(state.actor, state, batch))
    rows = [float(ac.pg_loss(state.actor, state, Batch(*(x[i:i + 1] for x in batch)))) for i in range(6)]
    assert whole == pytest.approx(np.mean(rows), rel=1e-5)
    q = ac.q_values(state, batch.obs, batch.actions)
    np.testing.assert_allclose(q[:, :2], ac.q_values(state, batch.obs[:2], batch.actions[:2]), rtol=1e-5)

    learner = Learner(LearnerConfig(actor_critic=ActorCriticConfig(algorithm="crossq", critic_hidden=(8,)),
                                    num_loops=2, minibatch_size=8, replay_capacity=64, pg_steps=3), OBS, ACT)
    learner_state = learner.init(jax.random.PRNGKey(0))
    learner_state = learner.add(learner_state, _batch(32), jnp.ones(32, bool))
    learner_state, _ = learner.train(learner_state)
    parents = learner.policy.init_genotypes(jax.random.PRNGKey(3), 4)
    offspring = learner.vary(learner_state, parents, jnp.array([0, 1], jnp.uint32))
    assert offspring.shape == parents.shape and bool(jnp.all(jnp.isfinite(offspring)))
    assert bool(jnp.all(jnp.any(offspring != parents, axis=1)))


def test_every_registered_module_builds_with_its_policy_head_and_own_fields():
    assert set(MODULES) == set(ALGORITHMS)
    for name, algorithm in ALGORITHMS.items():
        config = ActorCriticConfig(algorithm=name, critic_hidden=(4,), policy_hidden=(5,))
        ac = make_actor_critic(config, OBS, ACT)
        assert ac.policy.spec.head == algorithm.policy_head
        assert not set(algorithm.own_fields) & config.unused_fields
    assert {"tau", "alpha_init", "dropout"} <= ActorCriticConfig(algorithm="crossq").unused_fields
    assert "crossq" in ActorCriticConfig(algorithm="td3").unused_fields
    with pytest.raises(ValueError, match="algorithm must be one of"):
        ActorCriticConfig(algorithm="crossqq")


# ---- the module against a numpy CrossQ (float64): loss values, gradients, Adam's moments --------------------

def _np_brn(x, params, stats, train: bool, c: BatchRenormConfig, rd=None):
    """Batch renormalization of rows x; (output, (r, d)). `rd` given: r and d held at those values (what the
    stop-gradient means for a finite difference); the batch's mean and variance still move with x."""
    scale, bias = np.asarray(params["scale"], np.float64), np.asarray(params["bias"], np.float64)
    mean, var = np.asarray(stats["mean"], np.float64), np.asarray(stats["var"], np.float64)
    sigma = np.sqrt(var + c.epsilon)
    if not train:
        return (x - mean) / sigma * scale + bias, None
    batch_mean, batch_sigma = x.mean(0), np.sqrt(x.var(0) + c.epsilon)
    if rd is None:
        r = np.clip(batch_sigma / sigma, 1 / c.r_max, c.r_max) if int(stats["steps"]) >= c.warmup_steps else 1.0
        d = np.clip((batch_mean - mean) / sigma, -c.d_max, c.d_max) if int(stats["steps"]) >= c.warmup_steps else 0.0
        rd = (r, d)
    return ((x - batch_mean) / batch_sigma * rd[0] + rd[1]) * scale + bias, rd


def _np_q(critic, stats, i: int, obs, actions, train: bool, c: BatchRenormConfig, rds=None):
    """Critic i: BRN([s, a]) -> Dense -> ReLU -> BRN -> Dense(1) (one hidden layer); (Q [N], the layers' (r, d))."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64)[i], critic["VmapRenormCriticMLP_0"])
    s = jax.tree.map(lambda x: np.asarray(x)[i], stats["VmapRenormCriticMLP_0"])
    rds = rds or [None, None]
    h, rd0 = _np_brn(np.concatenate([obs, actions], 1), p["BatchRenorm_0"], s["BatchRenorm_0"], train, c, rds[0])
    h = np.maximum(h @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"], 0.0)
    h, rd1 = _np_brn(h, p["BatchRenorm_1"], s["BatchRenorm_1"], train, c, rds[1])
    return (h @ p["Dense_1"]["kernel"] + p["Dense_1"]["bias"])[:, 0], [rd0, rd1]


def _np_pi(actor, obs):
    layers = {k: jax.tree.map(lambda x: np.asarray(x, np.float64), v) for k, v in actor["params"].items()}
    h = np.maximum(obs @ layers["Dense_0"]["kernel"] + layers["Dense_0"]["bias"], 0.0)
    return np.tanh(h @ layers["Dense_1"]["kernel"] + layers["Dense_1"]["bias"])


def _gradient(loss, tree, step: float = 1e-6):
    """Central finite differences of a float64 loss of a parameter tree, leaf by leaf."""
    leaves, treedef = jax.tree.flatten(jax.tree.map(lambda x: np.array(x, np.float64), tree))
    grads = []
    for j, leaf in enumerate(leaves):
        g = np.zeros_like(leaf)
        for idx in np.ndindex(leaf.shape):
            for sign in (1, -1):
                moved = [x.copy() for x in leaves]
                moved[j][idx] += sign * step
                g[idx] += sign * loss(jax.tree.unflatten(treedef, moved)) / (2 * step)
        grads.append(g)
    return jax.tree.unflatten(treedef, grads)


@pytest.fixture(scope="module")
def renormalising():
    """A CrossQ past its warm-up with random parameters and running statistics near the joint batch's own (so
    that r and d are inside their clips and carry a gradient if one is let through), and a batch of 8."""
    config, ac, state = _crossq(crossq=CrossQConfig(renorm=BatchRenormConfig(warmup_steps=0)))
    rng = np.random.default_rng(11)
    critic = jax.tree.map(lambda x: jnp.asarray(rng.normal(0.0, 0.7, x.shape), jnp.float32), state.critic)
    net = critic["VmapRenormCriticMLP_0"]  # hidden units alive on most rows: a dead one has neither r nor gradient
    critic = {"VmapRenormCriticMLP_0": {**net, "Dense_0": {**net["Dense_0"], "bias": net["Dense_0"]["bias"] + 1.0}}}
    actor = jax.tree.map(lambda x: jnp.asarray(rng.normal(0.0, 0.7, x.shape), jnp.float32), state.actor)
    batch, key = _batch(8, seed=3, terminations=[0, 0, 1, 0, 0, 0, 1, 0]), jax.random.PRNGKey(4)
    next_actions = _np_next_actions(config, actor, batch, key)
    obs = np.concatenate([batch.obs, batch.next_obs]).astype(np.float64)
    actions = np.concatenate([batch.actions, next_actions])
    stats = jax.tree.map(np.array, state.critic_stats)  # writable copies
    for i in range(2):  # the input layer's running statistics near the rows' own, then the hidden layer's
        x = np.concatenate([obs, actions], 1)
        stats["VmapRenormCriticMLP_0"]["BatchRenorm_0"]["mean"][i] = x.mean(0) + 0.1
        stats["VmapRenormCriticMLP_0"]["BatchRenorm_0"]["var"][i] = x.var(0) * 1.3
        p = jax.tree.map(lambda v, i=i: np.asarray(v, np.float64)[i], critic["VmapRenormCriticMLP_0"])
        s = jax.tree.map(lambda v, i=i: np.asarray(v)[i], stats["VmapRenormCriticMLP_0"])
        h, _ = _np_brn(x, p["BatchRenorm_0"], s["BatchRenorm_0"], True, config.crossq.renorm)
        h = np.maximum(h @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"], 0.0)
        stats["VmapRenormCriticMLP_0"]["BatchRenorm_1"]["mean"][i] = h.mean(0) * 0.8
        stats["VmapRenormCriticMLP_0"]["BatchRenorm_1"]["var"][i] = h.var(0) * 1.5 + 0.01
    state = state.replace(actor=actor, critic=critic, critic_stats=jax.tree.map(jnp.asarray, stats))
    return config, ac, state, batch, key


def _np_next_actions(config, actor, batch, key):
    noise = np.clip(config.policy_noise * np.asarray(jax.random.normal(key, batch.actions.shape), np.float64),
                    -config.noise_clip, config.noise_clip)
    return np.clip(_np_pi(actor, np.asarray(batch.next_obs, np.float64)) + noise, -1.0, 1.0)


def _np_critic_loss(config, state, batch, key):
    """L(critic) = 1/2 sum_i mean (Q_i(s, a) - y)^2 from the joint training pass, y and every r, d held at the
    unperturbed critic's (their stop-gradients)."""
    c = config.crossq.renorm
    obs = np.concatenate([batch.obs, batch.next_obs]).astype(np.float64)
    actions = np.concatenate([np.asarray(batch.actions, np.float64), _np_next_actions(config, state.actor, batch,
                                                                                       key)])
    n = len(batch.rewards)
    base = [_np_q(state.critic, state.critic_stats, i, obs, actions, True, c) for i in range(2)]
    next_q = np.min([q[n:] for q, _ in base], axis=0)
    y = np.asarray(batch.rewards, np.float64) + config.discount * (1 - np.asarray(batch.terminations)) * next_q
    for _, rds in base:  # inside the clips: a gradient through r or d would show
        for r, d in rds:
            assert np.all((r > 1 / c.r_max) & (r < c.r_max)) and np.all(np.abs(d) < c.d_max)

    def loss(critic):
        return 0.5 * sum(np.mean((_np_q(critic, state.critic_stats, i, obs, actions, True, c, base[i][1])[0][:n]
                                  - y) ** 2) for i in range(2))

    return loss


def _np_actor_loss(config, state, batch):
    """-mean Q_1(s, pi(s)) with the first critic in evaluation mode (its running statistics)."""
    obs = np.asarray(batch.obs, np.float64)
    return lambda actor: -np.mean(_np_q(state.critic, state.critic_stats, 0, obs, _np_pi(actor, obs), False,
                                        config.crossq.renorm)[0])


def _first_moments(opt_state, b1: float, b2: float):
    """Adam's first moment after one step is (1 - b1) g: the gradient back; and mu^2 / nu = (1 - b1)^2 / (1 - b2)."""
    adam = opt_state[0]
    for mu, nu in zip(jax.tree.leaves(adam.mu), jax.tree.leaves(adam.nu)):
        moved = np.asarray(nu) > 1e-16
        np.testing.assert_allclose(np.asarray(mu)[moved] ** 2 / np.asarray(nu)[moved], (1 - b1) ** 2 / (1 - b2),
                                   rtol=1e-3)
    return jax.tree.map(lambda mu: np.asarray(mu, np.float64) / (1 - b1), adam.mu)


def test_the_critic_update_is_numpys_crossq_loss_and_gradient(renormalising):
    """The loss of the joint training pass (its first half Q(s, a), its second Q(s', a') under target smoothing
    from the live actor), the target and r, d without gradient, renormalization after each ReLU, Adam at
    b1 = 0.5: the update's loss and its gradient (Adam's first moment / (1 - b1)) are numpy's."""
    config, ac, state, batch, key = renormalising
    loss = _np_critic_loss(config, state, batch, key)
    updated, metrics = ac.update_critic(state, batch, key)
    assert float(metrics["critic_loss"]) == pytest.approx(loss(state.critic), rel=1e-4)
    expected = _gradient(loss, state.critic)
    got = _first_moments(updated.critic_opt, config.crossq.adam_b1, config.crossq.adam_b2)
    for path, g in jax.tree_util.tree_leaves_with_path(expected):
        np.testing.assert_allclose(_at(got, path), g, rtol=2e-3, atol=2e-5, err_msg=jax.tree_util.keystr(path))


def _at(tree, path):
    for entry in path:
        tree = tree[entry.key]
    return tree


def test_the_actor_update_follows_the_first_critic_in_evaluation_mode(renormalising):
    """-mean Q_1(s, pi(s)) through the running statistics (not the batch's), the first critic alone (not the
    minimum of two), Adam at b1 = 0.5: the update's loss and gradient are numpy's, and it moves the actor."""
    config, ac, state, batch, key = renormalising
    loss = _np_actor_loss(config, state, batch)
    updated, metrics = ac.update_actor(state, batch, key)
    assert float(metrics["actor_loss"]) == pytest.approx(loss(state.actor), rel=1e-4)
    assert float(ac.pg_loss(state.actor, state, batch)) == pytest.approx(loss(state.actor), rel=1e-4)
    expected = _gradient(loss, state.actor)
    got = _first_moments(updated.actor_opt, config.crossq.adam_b1, config.crossq.adam_b2)
    for path, g in jax.tree_util.tree_leaves_with_path(expected):
        np.testing.assert_allclose(_at(got, path), g, rtol=2e-3, atol=2e-5, err_msg=jax.tree_util.keystr(path))
    moved = jax.tree.map(lambda a, b: np.abs(np.asarray(a) - np.asarray(b)).max(), updated.actor, state.actor)
    assert min(jax.tree.leaves(moved)) > 0.5 * config.actor_lr  # Adam's first step: about lr on every parameter
    assert jax.tree.all(jax.tree.map(np.array_equal, updated.critic_stats, state.critic_stats))  # no statistics
