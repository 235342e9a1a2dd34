"""The learner's actor-critics and GAC loop, checked against independent float64 numpy references.

What is checked, on tiny networks (SMALL) and batches of N transitions:

* losses: TD3's, SAC's and DroQ's (dropout 0, so its LayerNorm critics have a numpy reference) critic and
  actor losses equal the numpy ones; with dropout > 0 DroQ's online critic, target critic and actor's critic
  really drop units while learning (but not in `q_values`);
* gradients: after one update from a fresh optimizer, Adam's first moment is (1 - b1) * the central finite
  difference gradient of the numpy loss, over every parameter, and the parameters moved by Adam's first step
  (-lr * g / (|g| + eps));
* targets: every algorithm soft-updates every leaf of the target critic after each critic step (QDax's PGA-ME
  schedule), TD3 every leaf of its target actor after each actor step; each update leaves the other networks
  untouched, and one `train()` soft-updates the target critic G * G_critic times;
* temperature: SAC / DroQ's log-alpha step is exactly Adam's first step on -mean(log pi + target_entropy);
* the GAC loop: one `train()` takes G * G_critic critic and G * G_actor actor Adam steps;
* and, coarser: the temperature's direction, DroQ's layer order, replay, PG variation and learning.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from point_env import PointReach

from learner.config import ActorCriticConfig, LearnerConfig, SinglePolicyConfig, TD3Config
from learner.gac import Learner, make_actor_critic
from learner.networks import CriticMLP, TwinCritic
from learner.replay import Batch, FIFOReplay
from learner.single_policy import SinglePolicyTrainer

OBS, ACT, N = 3, 2, 16
SMALL = dict(critic_hidden=(8, 8), policy_hidden=(5,))
ADAM_B1, ADAM_EPS = 0.9, 1e-8  # optax.adam's defaults


def _batch(seed=0, n=N) -> Batch:
    rng = np.random.default_rng(seed)
    return Batch(rng.normal(size=(n, OBS)).astype(np.float32), rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
                 rng.normal(size=n).astype(np.float32), rng.normal(size=(n, OBS)).astype(np.float32),
                 (rng.uniform(size=n) < 0.3).astype(np.float32))


# ---- shared helpers: trees, finite differences, Adam's first step ------------------------------


def to_np(tree):
    """A float64 numpy copy of a parameter tree."""
    return jax.tree.map(lambda x: np.array(x, np.float64), tree)


def _leaves(actual, expected):
    assert jax.tree.structure(actual) == jax.tree.structure(expected)
    return zip(jax.tree_util.tree_leaves_with_path(actual), jax.tree.leaves(expected))


def assert_trees_equal(actual, expected, what=""):
    for (path, a), e in _leaves(actual, expected):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(e), err_msg=what + jax.tree_util.keystr(path))


def assert_trees_close(actual, expected, rtol=1e-6, atol=1e-7, what=""):
    for (path, a), e in _leaves(actual, expected):
        np.testing.assert_allclose(np.asarray(a), np.asarray(e), rtol=rtol, atol=atol,
                                   err_msg=what + jax.tree_util.keystr(path))


def assert_every_leaf_changed(new, old, what=""):
    for (path, a), e in _leaves(new, old):
        assert not np.array_equal(np.asarray(a), np.asarray(e)), what + jax.tree_util.keystr(path)


def soft_update(new, target, tau):
    """The reference Polyak average tau * new + (1 - tau) * target, in float64."""
    return jax.tree.map(lambda n, t: tau * n + (1 - tau) * t, to_np(new), to_np(target))


def assert_soft_update(actual, new, old_target, tau, what=""):
    """Every leaf of `actual` is tau * new + (1 - tau) * old_target, and distinguishably so from old_target."""
    expected = soft_update(new, old_target, tau)
    for (path, e), t in _leaves(expected, to_np(old_target)):  # not vacuous: the update moves every leaf
        assert np.abs(e - t).max() > 1e-5, what + jax.tree_util.keystr(path)
    assert_trees_close(actual, expected, rtol=1e-6, atol=1e-7, what=what)


def jitter(tree, seed, scale=0.1):
    """Every leaf moved by N(0, scale^2) noise: no zero biases, no unit LayerNorm scales, distinct targets."""
    leaves, treedef = jax.tree.flatten(tree)
    rng = np.random.default_rng(seed)
    return treedef.unflatten([jnp.asarray(x + scale * rng.normal(size=x.shape), x.dtype) for x in leaves])


def fd_grad(loss, params, h=1e-6):
    """Central finite differences of a float64 numpy `loss(params)` with respect to every parameter."""
    leaves, treedef = jax.tree.flatten(to_np(params))
    grads = []
    for leaf in leaves:
        g = np.zeros_like(leaf)
        for idx in np.ndindex(leaf.shape):
            x = leaf[idx]
            leaf[idx] = x + h
            up = loss(treedef.unflatten(leaves))
            leaf[idx] = x - h
            down = loss(treedef.unflatten(leaves))
            leaf[idx] = x
            g[idx] = (up - down) / (2 * h)
        grads.append(g)
    return treedef.unflatten(grads)


def adam_state(opt_state) -> optax.ScaleByAdamState:
    """The ScaleByAdamState (count, mu, nu) inside an optax.adam state (a chain's tuple)."""
    is_adam = lambda s: isinstance(s, optax.ScaleByAdamState)  # noqa: E731
    found = [s for s in jax.tree.leaves(opt_state, is_leaf=is_adam) if is_adam(s)]
    assert len(found) == 1, opt_state
    return found[0]


def assert_adam_first_step(old, new, opt_state, grad, lr, what=""):
    """One optax.adam step from zeros with gradient `grad` (a float64 reference) took `old` to `new`:
    mu = (1 - b1) g, and with the bias corrections new = old - lr * g / (|g| + eps)."""
    adam = adam_state(opt_state)
    assert int(adam.count) == 1
    g_all = np.concatenate([g.ravel() for g in jax.tree.leaves(grad)])
    scale = np.abs(g_all).max()
    # Not vacuous: a sizeable gradient, spread over most parameters.
    assert scale > 1e-2, scale
    assert np.mean(np.abs(g_all) > 1e-3 * scale) > 0.6, np.mean(np.abs(g_all) > 1e-3 * scale)
    for (path, mu), g in _leaves(adam.mu, grad):
        np.testing.assert_allclose(np.asarray(mu), (1 - ADAM_B1) * g, rtol=1e-2, atol=1e-4 * (1 - ADAM_B1) * scale,
                                   err_msg=f"{what} mu{jax.tree_util.keystr(path)}")
    for ((path, n), o), g in zip(_leaves(new, old), jax.tree.leaves(grad)):
        n, o = np.asarray(n, np.float64), np.asarray(o, np.float64)
        clear = np.abs(g) > 1e-3 * scale  # where the sign and size of g are beyond doubt
        np.testing.assert_allclose(n[clear], (o - lr * g / (np.abs(g) + ADAM_EPS))[clear], rtol=0,
                                   atol=1e-3 * lr + 1e-6, err_msg=f"{what} params{jax.tree_util.keystr(path)}")
        assert np.all(np.abs(n - o) <= lr * (1 + 1e-3) + 1e-6), what  # Adam's first step never exceeds lr


# ---- numpy references --------------------------------------------------------------------------


def np_mlp(layers: dict, x, hidden_act, layer_norm=False):
    names = sorted(k for k in layers if k.startswith("Dense"))
    for i, name in enumerate(names):
        x = x @ np.asarray(layers[name]["kernel"], np.float64) + np.asarray(layers[name]["bias"], np.float64)
        if i < len(names) - 1:
            if layer_norm:  # flax.linen.LayerNorm, epsilon 1e-6
                ln = layers[f"LayerNorm_{i}"]
                x = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-6)
                x = x * np.asarray(ln["scale"], np.float64) + np.asarray(ln["bias"], np.float64)
            x = hidden_act(x)
    return x


def np_critics(params, obs, act, layer_norm=False) -> np.ndarray:
    """[num_critics, N] Q-values of the fused critics (Dense [-> LayerNorm] -> ReLU), without dropout."""
    tree = params["params"]["VmapCriticMLP_0"]
    x = np.concatenate([np.asarray(obs, np.float64), np.asarray(act, np.float64)], -1)
    num_critics = jax.tree.leaves(tree)[0].shape[0]
    return np.stack([np_mlp(jax.tree.map(lambda p, i=i: np.asarray(p)[i], tree), x, lambda h: np.maximum(h, 0),
                            layer_norm)[:, 0] for i in range(num_critics)])


def np_policy(params, obs):
    """The deterministic head's pre-tanh output (relu hidden layers, the default)."""
    return np_mlp(params["params"], obs, lambda h: np.maximum(h, 0))


def np_sample(params, obs, eps):
    """The squashed Gaussian head: torso layers, then the mean and log-std output layers."""
    layers = params["params"]
    names = sorted(k for k in layers if k.startswith("Dense"))
    w = lambda name: np.asarray(layers[name]["kernel"], np.float64)  # noqa: E731
    b = lambda name: np.asarray(layers[name]["bias"], np.float64)  # noqa: E731
    h = np.asarray(obs, np.float64)
    for name in names[:-2]:
        h = np.maximum(h @ w(name) + b(name), 0)
    mean = h @ w(names[-2]) + b(names[-2])
    log_std = np.clip(h @ w(names[-1]) + b(names[-1]), -5, 2)
    eps = np.asarray(eps, np.float64)
    u = mean + np.exp(log_std) * eps
    log_det = np.log(4.0) - 2 * u - 2 * np.logaddexp(0.0, -2 * u)  # log(1 - tanh(u)^2), exact in float64
    logp = (-0.5 * eps ** 2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1) - log_det.sum(-1)
    return np.tanh(u), logp


def test_squashed_gaussian_log_prob_is_exact_for_wide_policies():
    """Pre-tanh values past 20 (log-std at its bound 2): log pi matches float64, where a +1e-6 inside the log
    would cap each dimension's tanh correction at -log(1e-6) = 13.8."""
    from learner.sac import sample_action

    policy = make_actor_critic(ActorCriticConfig("sac", **SMALL), OBS, ACT).policy
    params = policy.init(jax.random.PRNGKey(0))
    layers = dict(params["params"])
    names = sorted(k for k in layers if k.startswith("Dense"))
    layers[names[-1]] = {"kernel": jnp.zeros_like(layers[names[-1]]["kernel"]),
                         "bias": jnp.full_like(layers[names[-1]]["bias"], 2.0)}
    params = {"params": layers}
    obs, key = jnp.asarray(_batch(3, n=256).obs), jax.random.PRNGKey(5)
    action, log_prob = sample_action(policy, params, obs, key)
    expected_action, expected = np_sample(params, obs, jax.random.normal(key, (256, ACT)))
    assert expected.max() > 30  # beyond what a capped correction reaches (about -6 + 2 x 13.8 here)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(action, expected_action, atol=1e-6)


def np_normal(key, shape):
    return np.asarray(jax.random.normal(key, shape), np.float64)


def ref_critic_loss(config: ActorCriticConfig, state, batch: Batch, key):
    """The critic loss as a numpy function of the critic's parameters (the draws are the update's own:
    TD3's smoothing noise from `key`; SAC's next-action eps from the first of split(key, 3))."""
    if config.algorithm == "td3":
        noise = np.clip(config.policy_noise * np_normal(key, batch.actions.shape), -config.noise_clip,
                        config.noise_clip)
        next_a = np.clip(np.tanh(np_policy(state.target_actor, batch.next_obs)) + noise, -1, 1)
        next_v = np_critics(state.target_critic, batch.next_obs, next_a).min(0)
        layer_norm = False
    else:
        layer_norm = config.algorithm == "droq"
        eps = np_normal(jax.random.split(key, 3)[0], batch.actions.shape)
        next_a, next_logp = np_sample(state.actor, batch.next_obs, eps)
        alpha = np.exp(np.float64(state.log_alpha))
        next_v = np_critics(state.target_critic, batch.next_obs, next_a, layer_norm).min(0) - alpha * next_logp
    y = batch.rewards + config.discount * (1 - batch.terminations) * next_v
    return lambda critic: ((np_critics(critic, batch.obs, batch.actions, layer_norm) - y) ** 2).mean(1).sum()


def ref_actor_loss(config: ActorCriticConfig, state, batch: Batch, key):
    """The actor loss as a numpy function of the actor's parameters (SAC's eps: the first of split(key))."""
    if config.algorithm == "td3":
        return lambda actor: -np_critics(state.critic, batch.obs, np.tanh(np_policy(actor, batch.obs)))[0].mean()
    layer_norm = config.algorithm == "droq"
    eps = np_normal(jax.random.split(key)[0], batch.actions.shape)
    alpha = np.exp(np.float64(state.log_alpha))

    def loss(actor):
        a, logp = np_sample(actor, batch.obs, eps)
        return (alpha * logp - np_critics(state.critic, batch.obs, a, layer_norm).min(0)).mean()

    return loss


def _jittered_state(ac, seed=0):
    """A fresh state whose networks all have random, distinct parameters (targets unlike the online ones)."""
    state = ac.init(jax.random.PRNGKey(seed))
    fields = ("actor", "critic", "target_actor", "target_critic") if ac.name == "td3" else (
        "actor", "critic", "target_critic")
    state = state.replace(**{f: jitter(getattr(state, f), seed=10 * seed + i) for i, f in enumerate(fields)})
    if ac.name == "td3":
        return state
    # A narrower Gaussian (log std about -1): pre-tanh actions stay well inside the range where float32's
    # log(1 - tanh(u)^2 + 1e-6) is accurate (at |u| > ~5 rounding moves log pi by 1e-3 or more).
    layers = dict(state.actor["params"])
    log_std = sorted(k for k in layers if k.startswith("Dense"))[-1]
    layers[log_std] = {"kernel": 0.2 * layers[log_std]["kernel"], "bias": layers[log_std]["bias"] - 1.0}
    return state.replace(actor={**state.actor, "params": layers})


# ---- TD3 ---------------------------------------------------------------------------------------


def test_td3_target_and_losses_match_numpy():
    config = ActorCriticConfig("td3", **SMALL)
    td3 = make_actor_critic(config, OBS, ACT)
    state = td3.init(jax.random.PRNGKey(0))
    # Targets that differ from the online networks, so the test tells them apart.
    state = state.replace(target_actor=td3.init(jax.random.PRNGKey(1)).actor,
                          target_critic=td3.init(jax.random.PRNGKey(2)).critic)
    batch, key = _batch(), jax.random.PRNGKey(3)
    _, metrics = td3.update_critic(state, batch, key)

    noise = np.clip(0.2 * np.asarray(jax.random.normal(key, batch.actions.shape)), -0.5, 0.5)
    next_a = np.clip(np.tanh(np_policy(state.target_actor, batch.next_obs)) + noise, -1, 1)
    y = batch.rewards + 0.99 * (1 - batch.terminations) * np_critics(state.target_critic, batch.next_obs, next_a).min(0)
    q = np_critics(state.critic, batch.obs, batch.actions)
    expected = ((q - y) ** 2).mean(1).sum()
    np.testing.assert_allclose(metrics["critic_loss"], expected, rtol=1e-4)

    new_state, metrics = td3.update_actor(state, batch, key)
    pi = np.tanh(np_policy(state.actor, batch.obs))
    np.testing.assert_allclose(metrics["actor_loss"], -np_critics(state.critic, batch.obs, pi)[0].mean(), rtol=1e-4)
    # Soft target update with tau = 0.005 after the actor step.
    leaf = lambda t: np.asarray(jax.tree.leaves(t)[0])  # noqa: E731
    np.testing.assert_allclose(leaf(new_state.target_actor),
                               0.005 * leaf(new_state.actor) + 0.995 * leaf(state.target_actor), rtol=1e-5, atol=1e-7)


def test_td3_at_crossqs_settings_targets_from_the_live_actor_and_moves_adam_at_b1():
    """The control of docs/crossq.md: `td3.target_actor = false` takes a' from the live actor and keeps no target
    actor; `td3.adam_b1` is the actor's and the critics' b1 (after one step Adam's mu^2 / nu is (1 - b1)^2 /
    (1 - b2) for every parameter: 250 at b1 = 0.5, 10 at optax's 0.9)."""
    config = ActorCriticConfig("td3", **SMALL, td3=TD3Config(adam_b1=0.5, target_actor=False))
    td3 = make_actor_critic(config, OBS, ACT)
    state = _jittered_state(td3)
    assert state.target_actor is None
    batch, key = _batch(), jax.random.PRNGKey(3)
    after_critic, metrics = td3.update_critic(state, batch, key)
    noise = np.clip(0.2 * np.asarray(jax.random.normal(key, batch.actions.shape)), -0.5, 0.5)
    next_a = np.clip(np.tanh(np_policy(state.actor, batch.next_obs)) + noise, -1, 1)  # the live actor's
    y = batch.rewards + 0.99 * (1 - batch.terminations) * np_critics(state.target_critic, batch.next_obs, next_a).min(0)
    expected = ((np_critics(state.critic, batch.obs, batch.actions) - y) ** 2).mean(1).sum()
    np.testing.assert_allclose(metrics["critic_loss"], expected, rtol=1e-4)
    after_actor, _ = td3.update_actor(after_critic, batch, key)
    assert after_actor.target_actor is None
    for opt in (after_critic.critic_opt, after_actor.actor_opt):
        adam = opt[0]
        for mu, nu in zip(jax.tree.leaves(adam.mu), jax.tree.leaves(adam.nu)):
            moved = np.asarray(nu) > 1e-20
            np.testing.assert_allclose(np.asarray(mu)[moved] ** 2 / np.asarray(nu)[moved], 250.0, rtol=1e-3)


def test_td3_soft_updates_the_target_critic_after_each_critic_step_and_the_target_actor_after_each_actor_step():
    config = ActorCriticConfig("td3", **SMALL)
    td3 = make_actor_critic(config, OBS, ACT)
    state, batch, key = _jittered_state(td3), _batch(2), jax.random.PRNGKey(5)

    after_critic, _ = jax.jit(td3.update_critic)(state, batch, key)
    assert_every_leaf_changed(after_critic.critic, state.critic, "critic")
    for name in ("actor", "target_actor", "actor_opt"):
        assert_trees_equal(getattr(after_critic, name), getattr(state, name), name)
    assert_soft_update(after_critic.target_critic, after_critic.critic, state.target_critic, config.tau,
                       "target_critic")

    after_actor, _ = jax.jit(td3.update_actor)(state, batch, key)
    assert_every_leaf_changed(after_actor.actor, state.actor, "actor")
    for name in ("critic", "critic_opt", "target_critic"):
        assert_trees_equal(getattr(after_actor, name), getattr(state, name), name)
    assert_soft_update(after_actor.target_actor, after_actor.actor, state.target_actor, config.tau, "target_actor")


# ---- SAC / DroQ --------------------------------------------------------------------------------


def test_sac_target_and_losses_match_numpy():
    sac = make_actor_critic(ActorCriticConfig("sac", alpha_init=0.7, **SMALL), OBS, ACT)
    state = sac.init(jax.random.PRNGKey(0))
    state = state.replace(target_critic=sac.init(jax.random.PRNGKey(2)).critic)
    batch, key = _batch(1), jax.random.PRNGKey(4)
    _, metrics = sac.update_critic(state, batch, key)
    k_action, _, _ = jax.random.split(key, 3)
    eps = np.asarray(jax.random.normal(k_action, batch.actions.shape))
    next_a, next_logp = np_sample(state.actor, batch.next_obs, eps)
    soft = np_critics(state.target_critic, batch.next_obs, next_a).min(0) - 0.7 * next_logp
    y = batch.rewards + 0.99 * (1 - batch.terminations) * soft
    expected = ((np_critics(state.critic, batch.obs, batch.actions) - y) ** 2).mean(1).sum()
    np.testing.assert_allclose(metrics["critic_loss"], expected, rtol=1e-4)

    _, metrics = sac.update_actor(state, batch, key)
    k_action, _ = jax.random.split(key)
    a, logp = np_sample(state.actor, batch.obs, np.asarray(jax.random.normal(k_action, batch.actions.shape)))
    expected = (0.7 * logp - np_critics(state.critic, batch.obs, a).min(0)).mean()
    np.testing.assert_allclose(metrics["actor_loss"], expected, rtol=1e-4)


def _zero_output_layer(critic):
    """The critics' last Dense kernel zeroed: Q = its bias, whatever the hidden units (and their dropout)."""
    params = jax.tree.map(lambda x: x, critic)  # a new container for every dict (the leaves are shared)
    out = params["params"]["VmapCriticMLP_0"]["Dense_2"]
    out["kernel"] = jnp.zeros_like(out["kernel"])
    return params


def test_droq_losses_match_numpy_without_dropout_and_dropout_is_on_in_every_update():
    config = ActorCriticConfig("droq", dropout=0.0, alpha_init=0.7, **SMALL)
    droq = make_actor_critic(config, OBS, ACT)
    state, batch, key = _jittered_state(droq), _batch(3), jax.random.PRNGKey(6)  # jittered LayerNorm parameters
    update_critic, update_actor = jax.jit(droq.update_critic), jax.jit(droq.update_actor)
    critic_loss = lambda s: float(update_critic(s, batch, key)[1]["critic_loss"])  # noqa: E731
    actor_loss = lambda s: float(update_actor(s, batch, key)[1]["actor_loss"])  # noqa: E731

    # Dropout 0: Dense -> LayerNorm -> ReLU critics, as numpy computes them.
    np.testing.assert_allclose(critic_loss(state), ref_critic_loss(config, state, batch, key)(state.critic), rtol=1e-4)
    np.testing.assert_allclose(actor_loss(state), ref_actor_loss(config, state, batch, key)(state.actor), rtol=1e-4)
    np.testing.assert_allclose(droq.q_values(state, batch.obs, batch.actions),
                               np_critics(state.critic, batch.obs, batch.actions, layer_norm=True), rtol=1e-4,
                               atol=1e-5)

    # Dropout 0.3, the same parameters: every critic evaluation of an update drops units...
    dropped = make_actor_critic(dataclasses.replace(config, dropout=0.3), OBS, ACT)
    assert jax.tree.structure(dropped.init(jax.random.PRNGKey(0))) == jax.tree.structure(state)
    critic_loss_d = lambda s: float(jax.jit(dropped.update_critic)(s, batch, key)[1]["critic_loss"])  # noqa: E731
    actor_loss_d = lambda s: float(jax.jit(dropped.update_actor)(s, batch, key)[1]["actor_loss"])  # noqa: E731
    # ... the online critic's (the target critic made blind to its hidden units, hence to dropout) ...
    blind_target = state.replace(target_critic=_zero_output_layer(state.target_critic))
    assert abs(critic_loss_d(blind_target) - critic_loss(blind_target)) > 1e-3 * critic_loss(blind_target)
    # ... the target critic's (the online critic made blind) ...
    blind_online = state.replace(critic=_zero_output_layer(state.critic))
    assert abs(critic_loss_d(blind_online) - critic_loss(blind_online)) > 1e-3 * critic_loss(blind_online)
    # ... and the critic in the actor's loss ...
    assert abs(actor_loss_d(state) - actor_loss(state)) > 1e-3 * abs(actor_loss(state))
    # ... but not the critics' evaluation.
    np.testing.assert_array_equal(dropped.q_values(state, batch.obs, batch.actions),
                                  droq.q_values(state, batch.obs, batch.actions))


@pytest.mark.parametrize("algorithm", ["sac", "droq"])
def test_sac_soft_updates_every_target_leaf_after_the_critic_step_only(algorithm):
    config = ActorCriticConfig(algorithm, alpha_init=0.7, **SMALL)
    sac = make_actor_critic(config, OBS, ACT)
    state, batch, key = _jittered_state(sac), _batch(4), jax.random.PRNGKey(7)

    after_critic, _ = jax.jit(sac.update_critic)(state, batch, key)
    assert_every_leaf_changed(after_critic.critic, state.critic, "critic")
    for name in ("actor", "log_alpha", "actor_opt", "alpha_opt"):
        assert_trees_equal(getattr(after_critic, name), getattr(state, name), name)
    assert_soft_update(after_critic.target_critic, after_critic.critic, state.target_critic, config.tau,
                       "target_critic")

    after_actor, _ = jax.jit(sac.update_actor)(state, batch, key)
    assert_every_leaf_changed(after_actor.actor, state.actor, "actor")
    assert after_actor.log_alpha != state.log_alpha
    for name in ("critic", "target_critic", "critic_opt"):
        assert_trees_equal(getattr(after_actor, name), getattr(state, name), name)


@pytest.mark.parametrize("algorithm", ["sac", "droq"])
def test_temperature_step_is_adams_first_step_on_the_alpha_loss_gradient(algorithm):
    """L_alpha = -mean(log_alpha * (log pi + target_entropy)): dL/dlog_alpha = -mean(log pi - |A|)."""
    config = ActorCriticConfig(algorithm, alpha_init=0.7, alpha_lr=5e-3, **SMALL)
    sac = make_actor_critic(config, OBS, ACT)
    state, batch, key = _jittered_state(sac), _batch(5), jax.random.PRNGKey(8)
    new, metrics = jax.jit(sac.update_actor)(state, batch, key)

    _, logp = np_sample(state.actor, batch.obs, np_normal(jax.random.split(key)[0], batch.actions.shape))
    g = -np.mean(logp + (-ACT))
    assert abs(g) > 0.1  # far from the target entropy: the step's sign and size are beyond doubt
    np.testing.assert_allclose(metrics["entropy"], -logp.mean(), rtol=1e-5)
    np.testing.assert_allclose(metrics["alpha"], 0.7, rtol=1e-6)  # the temperature the losses used
    adam = adam_state(new.alpha_opt)
    assert int(adam.count) == 1
    np.testing.assert_allclose(adam.mu, (1 - ADAM_B1) * g, rtol=1e-4)
    np.testing.assert_allclose(new.log_alpha, np.log(0.7) - config.alpha_lr * g / (abs(g) + ADAM_EPS), rtol=0,
                               atol=1e-6)


@pytest.mark.parametrize("log_std_bias, direction", [(0.0, -1), (-5.0, +1)])
def test_temperature_moves_towards_the_target_entropy(log_std_bias, direction):
    """Entropy above -|A| lowers alpha; a nearly deterministic policy (entropy below) raises it."""
    sac = make_actor_critic(ActorCriticConfig("sac", **SMALL), OBS, ACT)
    state = sac.init(jax.random.PRNGKey(0))
    layers = dict(state.actor["params"])
    last = sorted(k for k in layers if k.startswith("Dense"))[-1]
    layers[last] = {"kernel": jnp.zeros_like(layers[last]["kernel"]),
                    "bias": jnp.full_like(layers[last]["bias"], log_std_bias)}
    state = state.replace(actor={"params": layers})
    new, metrics = sac.update_actor(state, _batch(), jax.random.PRNGKey(1))
    assert (metrics["entropy"] > -ACT) == (direction < 0)
    assert np.sign(float(new.log_alpha - state.log_alpha)) == direction


def test_droq_critics_have_dropout_then_layer_norm_before_each_activation():
    calls = []

    def record(next_fun, args, kwargs, context):
        if context.method_name == "__call__" and not isinstance(context.module, (CriticMLP, TwinCritic)):
            calls.append(type(context.module).__name__)
        return next_fun(*args, **kwargs)

    droq = TwinCritic((8, 8), dropout_rate=0.01, layer_norm=True)
    obs, act = jnp.ones((4, OBS)), jnp.ones((4, ACT))
    params = droq.init({"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, obs, act)
    with nn.intercept_methods(record):
        droq.apply(params, obs, act, deterministic=False, rngs={"dropout": jax.random.PRNGKey(2)})
    assert calls == ["Dense", "Dropout", "LayerNorm", "Dense", "Dropout", "LayerNorm", "Dense"]
    q1 = droq.apply(params, obs, act, deterministic=False, rngs={"dropout": jax.random.PRNGKey(3)})
    q2 = droq.apply(params, obs, act, deterministic=False, rngs={"dropout": jax.random.PRNGKey(4)})
    assert not np.allclose(q1, q2)  # dropout is active while learning
    np.testing.assert_array_equal(droq.apply(params, obs, act), droq.apply(params, obs, act))

    sac_critic = make_actor_critic(ActorCriticConfig("sac", **SMALL), OBS, ACT).init(jax.random.PRNGKey(0)).critic
    droq_critic = make_actor_critic(ActorCriticConfig("droq", **SMALL), OBS, ACT).init(jax.random.PRNGKey(0)).critic
    assert not any("LayerNorm" in k for k in sac_critic["params"]["VmapCriticMLP_0"])
    assert sorted(k for k in droq_critic["params"]["VmapCriticMLP_0"] if "LayerNorm" in k) == ["LayerNorm_0",
                                                                                               "LayerNorm_1"]


# ---- gradients: Adam's first moment against finite differences of the numpy losses --------------


@pytest.mark.parametrize("algorithm, part", [("td3", "critic"), ("td3", "actor"), ("sac", "critic"),
                                             ("sac", "actor"), ("droq", "critic"), ("droq", "actor")])
def test_first_update_follows_the_finite_difference_gradient_of_the_numpy_loss(algorithm, part):
    """DroQ with dropout 0 (its LayerNorms included). SAC's actor loss: the update's own eps, held fixed."""
    lr = {"critic": 1e-2, "actor": 2e-2}[part]
    config = ActorCriticConfig(algorithm, alpha_init=0.7, dropout=0.0, critic_lr=1e-2, actor_lr=2e-2, **SMALL)
    ac = make_actor_critic(config, OBS, ACT)
    state, batch, key = _jittered_state(ac, seed=1), _batch(6), jax.random.PRNGKey(9)
    reference = (ref_critic_loss if part == "critic" else ref_actor_loss)(config, state, batch, key)
    new, metrics = jax.jit(getattr(ac, f"update_{part}"))(state, batch, key)

    np.testing.assert_allclose(metrics[f"{part}_loss"], reference(getattr(state, part)), rtol=1e-4)
    grad = fd_grad(reference, getattr(state, part))
    assert_adam_first_step(getattr(state, part), getattr(new, part), getattr(new, f"{part}_opt"), grad, lr, part)


# ---- replay and the GAC learner ----------------------------------------------------------------


def test_fifo_replay_overwrites_the_oldest_rows_and_skips_padding():
    replay = FIFOReplay(capacity=5)
    state = replay.init(1, 1)
    add = jax.jit(replay.add, donate_argnums=0)

    def rows(values):
        v = np.asarray(values, np.float32)
        return Batch(v[:, None], v[:, None], v, v[:, None], np.zeros_like(v))

    state = add(state, rows([1, 2, -1, 3]), np.array([1, 1, 0, 1], bool))  # -1 is padding
    assert int(state.size) == 3 and int(state.position) == 3
    state = add(state, rows([4, 5, 6, 7]), np.ones(4, bool))
    assert int(state.size) == 5 and int(state.position) == 2
    # Slots 0-1 now hold 6, 7 (the oldest, 1 and 2, were overwritten); 3, 4, 5 remain in order.
    np.testing.assert_array_equal(state.data.rewards, [6, 7, 3, 4, 5])
    state = add(state, rows(list(range(10, 17))), np.ones(7, bool))  # more than the capacity at once
    assert sorted(np.asarray(state.data.rewards).tolist()) == [12, 13, 14, 15, 16]
    sample = replay.sample(state, jax.random.PRNGKey(0), 100)
    assert set(np.asarray(sample.rewards).tolist()) <= {12, 13, 14, 15, 16}


@pytest.mark.parametrize("algorithm", ["td3", "sac"])
@pytest.mark.parametrize("loops, critic_steps, actor_steps", [(3, 2, 1), (2, 0, 3), (2, 3, 0)])
def test_train_takes_num_loops_times_critic_and_actor_steps(algorithm, loops, critic_steps, actor_steps):
    config = LearnerConfig(ActorCriticConfig(algorithm, **SMALL), num_loops=loops, critic_steps=critic_steps,
                           actor_steps=actor_steps, minibatch_size=8, replay_capacity=64, unroll=1)
    learner = Learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0))
    state = learner.add(state, _batch(7, n=64), np.ones(64, bool))
    before = to_np(state.ac)  # train() donates its state

    def counts(ac):
        names = ("critic_opt", "actor_opt") + (("alpha_opt",) if algorithm == "sac" else ())
        return {name: int(adam_state(getattr(ac, name)).count) for name in names}

    state, metrics = learner.train(state)
    assert ("critic_loss" in metrics) == (critic_steps > 0) and ("actor_loss" in metrics) == (actor_steps > 0)
    assert all(np.isfinite(v) for v in jax.device_get(metrics).values())  # no mean over steps that did not run
    expected = {"critic_opt": loops * critic_steps, "actor_opt": loops * actor_steps}
    if algorithm == "sac":
        expected["alpha_opt"] = loops * actor_steps  # the temperature steps with the actor
    assert counts(state.ac) == expected
    # No step, no change: the actor (and TD3's target actor) moves with actor steps, the critic and its
    # target with critic steps.
    moved_by = {"actor": actor_steps, "critic": critic_steps, "target_critic": critic_steps}
    if algorithm == "td3":
        moved_by.update(target_actor=actor_steps)
    for name, steps in moved_by.items():
        (assert_every_leaf_changed if steps else assert_trees_equal)(getattr(state.ac, name), getattr(before, name),
                                                                      name)


@pytest.mark.parametrize("algorithm", ["td3", "sac", "droq"])
def test_train_soft_updates_the_target_critic_once_per_critic_step(algorithm):
    """With the critic frozen (critic_lr 0), k soft updates take the target to critic + (1 - tau)^k (target -
    critic): after G = 3 loops of G_critic = 2, k is 6 (QDax's schedule), not 3 (once per actor step)."""
    tau, loops, critic_steps = 0.1, 3, 2
    ac = ActorCriticConfig(algorithm, tau=tau, critic_lr=0.0, **SMALL)
    config = LearnerConfig(ac, num_loops=loops, critic_steps=critic_steps, actor_steps=1, minibatch_size=8,
                           replay_capacity=64, unroll=1)
    learner = Learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0))
    state = state._replace(ac=state.ac.replace(target_critic=jitter(state.ac.critic, 1)))
    state = learner.add(state, _batch(7, n=64), np.ones(64, bool))
    critic, target = to_np(state.ac.critic), to_np(state.ac.target_critic)
    state, _ = learner.train(state)
    assert_trees_equal(state.ac.critic, critic, "critic")  # frozen
    k = loops * critic_steps
    expected = jax.tree.map(lambda c, t: c + (1 - tau) ** k * (t - c), critic, target)
    assert_trees_close(state.ac.target_critic, expected, rtol=1e-5, atol=1e-6)


def test_pg_variation_draws_one_batch_per_step_for_every_offspring():
    """QDax's PG emitter: each of the G_PG steps samples one transition batch that all offspring use, so the
    same parent twice in a batch gives the same offspring twice, and an offspring does not depend on the
    other parents it is varied with."""
    config = LearnerConfig(ActorCriticConfig("td3", **SMALL), num_loops=2, replay_capacity=256, minibatch_size=16,
                           pg_steps=5)
    learner = Learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0))
    state = learner.add(state, _batch(9, n=256), np.ones(256, bool))
    state, _ = learner.train(state)
    parents = learner.policy.init_genotypes(jax.random.PRNGKey(7), 3)
    key = jax.random.PRNGKey(8)
    twice = np.asarray(learner.vary(state, parents[np.array([0, 0, 1])], key))
    np.testing.assert_array_equal(twice[0], twice[1])
    assert not np.allclose(twice[0], parents[0])
    alone = np.asarray(learner.vary(state, parents[:1], key))
    np.testing.assert_allclose(alone[0], twice[0], rtol=1e-5, atol=1e-6)


def test_pg_variation_gives_each_offspring_its_own_key():
    """SAC's PG loss samples actions: the same parent twice draws two samples, two offspring (every parent
    had the same key, so a stochastic loss drew the same noise for all offspring)."""
    config = LearnerConfig(ActorCriticConfig("sac", **SMALL), num_loops=2, replay_capacity=256, minibatch_size=16,
                           pg_steps=5)
    learner = Learner(config, OBS, ACT)
    state = learner.add(learner.init(jax.random.PRNGKey(0)), _batch(9, n=256), np.ones(256, bool))
    state, _ = learner.train(state)
    parent = learner.policy.init_genotypes(jax.random.PRNGKey(7), 1)
    twice = np.asarray(learner.vary(state, parent[np.array([0, 0])], jax.random.PRNGKey(8)))
    assert not np.allclose(twice[0], twice[1])


@pytest.mark.parametrize("algorithm", ["td3", "sac"])
def test_pg_variation_raises_the_critics_value_of_the_offspring(algorithm):
    # A small temperature, so SAC's variation climbs mostly Q rather than entropy.
    config = LearnerConfig(ActorCriticConfig(algorithm, critic_hidden=(32, 32), alpha_init=0.01), num_loops=50,
                           replay_capacity=4096, minibatch_size=64, pg_steps=30)
    learner = Learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0))
    batch = _batch(5, n=2048)
    # Reward favours action = tanh(obs[:2]): the critic learns a slope the PG steps can climb.
    batch = batch._replace(rewards=-np.sum((batch.actions - np.tanh(batch.obs[:, :ACT])) ** 2, axis=1))
    state = learner.add(state, batch, np.ones(2048, bool))
    state, _ = learner.train(state)
    parents = learner.policy.init_genotypes(jax.random.PRNGKey(7), 8)
    offspring = learner.vary(state, parents, jax.random.PRNGKey(8))
    assert offspring.shape == parents.shape and not np.allclose(offspring, parents)

    def value(genotype):
        actions = learner.policy.act(learner.policy.unravel(genotype), jnp.asarray(batch.obs))
        return jnp.mean(jnp.min(learner.algorithm.q_values(state.ac, jnp.asarray(batch.obs), actions), axis=0))

    before = np.array([value(g) for g in parents])
    after = np.array([value(g) for g in offspring])
    assert (after > before).all(), (before, after)


@pytest.mark.parametrize("algorithm", ["td3", "sac"])
def test_single_policy_training_improves_point_reach_returns(algorithm):
    """On PointReach (tests/point_env.py) a few seconds of training beats the initial policy by 4+."""
    env = PointReach()
    learner = Learner(LearnerConfig(ActorCriticConfig(algorithm, critic_hidden=(64, 64)), minibatch_size=128,
                                    replay_capacity=50_000), env.obs_size, env.action_size)
    # TD3: 2 critic updates and 1 actor update after each step of the 8 environments; SAC: 1 and 1
    ratio, delay = (0.25, 2) if algorithm == "td3" else (0.125, 1)
    config = SinglePolicyConfig(warmup_steps=50, critic_updates_per_transition=ratio, policy_delay=delay)
    trainer = SinglePolicyTrainer(env, learner, config, num_envs=8, episode_length=20)
    for seed in (0, 1):
        state = trainer.init(jax.random.PRNGKey(seed))
        before = float(trainer.evaluate(state, jax.random.PRNGKey(100), num_episodes=32))
        state, _ = trainer.run(state, num_steps=1500)
        after = float(trainer.evaluate(state, jax.random.PRNGKey(100), num_episodes=32))
        assert after - before > 4.0, (algorithm, seed, before, after)
