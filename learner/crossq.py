"""CrossQ (Bhatt, Palenicek et al., ICLR 2024) on the TD3 base, as a GAC actor-critic.

CrossQ keeps TD3's deterministic actor and twin critics and changes the critics: no target networks, batch
renormalization in each critic (on its input and after every hidden activation) and one joint forward pass
of the current and next state-action pairs, so that both are normalised by the same statistics.

    a'  = clip(pi(s') + clip(eps, -c, c), -1, 1),  eps ~ N(0, sigma^2)     (TD3's target smoothing, live actor)
    [Q_i(s, a); Q_i(s', a')] = Q_i([s; s'], [a; a'])      one call in training mode on 2N rows (BRN statistics
                                                           of both halves together; its running ones updated)
    y   = r + gamma * (1 - done) * stop_gradient(min_i Q_i(s', a'))
    L_critic = 1/2 sum_i mean_batch (Q_i(s, a) - y)^2
Actor (and PG variation): L_actor = -mean_batch Q_1(s, pi(s)), the critic in evaluation mode (BRN's running
statistics, never the batch's: an offspring's gradient does not depend on which rows share its batch).

Batch renormalization (Ioffe 2017), per feature, training mode:
    x_hat = (x - mu_B) / sigma_B * r + d,   r = clip(sigma_B / sigma, 1/r_max, r_max),
                                            d = clip((mu_B - mu) / sigma, -d_max, d_max)   (no gradient)
    r = 1, d = 0 for the first `warmup_steps` training calls (plain batch normalization);
    mu <- m mu + (1 - m) mu_B,  sigma^2 <- m sigma^2 + (1 - m) sigma_B^2
evaluation mode: x_hat = (x - mu) / sigma; then gamma * x_hat + beta. sigma_B^2 is the batch's biased
variance, and every sigma has epsilon added to its variance. (sbx's layer, after the warm-up, normalises by the
batch mean shifted by d sqrt(sigma_B^2) / r and the variance sigma_B^2 / r^2, epsilon added after: the same but
where sigma_B^2 is near epsilon, a unit almost constant over the batch, whose d it shrinks and this one does not.)

Departures from the paper (its code's TD3 mode), each a choice of this framework: the actor has no batch
renormalization (policies are the archive's plain MLP genotypes, evaluated without statistics); the actor's
loss reads the first critic (TD3's Q_1, as this project's TD3) where CrossQ's code takes the minimum; the
actor's update count is the learner's G_actor per loop (the preset's G_critic = 2, G_actor = 1, PGA-ME's, where
CrossQ's code updates the actor every 3rd critic step). PG variation's Adam is the learner's (b1 0.9, `pg_lr`).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax

from learner.algorithm import ActorCritic
from learner.config import ActorCriticConfig, BatchRenormConfig
from learner.networks import PolicyNetwork, first_critic
from learner.replay import Batch


class BatchRenorm(nn.Module):
    """Batch renormalization of the last axis (`train`: the batch's statistics, renormalised after the
    warm-up, and the running ones updated in the "batch_stats" collection; else the running statistics)."""

    config: BatchRenormConfig = BatchRenormConfig()

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        c, features = self.config, x.shape[-1]
        mean = self.variable("batch_stats", "mean", jnp.zeros, (features,), jnp.float32)
        var = self.variable("batch_stats", "var", jnp.ones, (features,), jnp.float32)
        steps = self.variable("batch_stats", "steps", jnp.zeros, (), jnp.int32)
        scale = self.param("scale", nn.initializers.ones, (features,))
        bias = self.param("bias", nn.initializers.zeros, (features,))
        sigma = jnp.sqrt(var.value + c.epsilon)
        if not train:
            return (x - mean.value) / sigma * scale + bias
        axes = tuple(range(x.ndim - 1))
        batch_mean, batch_var = jnp.mean(x, axes), jnp.var(x, axes)
        batch_sigma = jnp.sqrt(batch_var + c.epsilon)
        warmed_up = steps.value >= c.warmup_steps
        r = jnp.where(warmed_up, jnp.clip(batch_sigma / sigma, 1.0 / c.r_max, c.r_max), 1.0)
        d = jnp.where(warmed_up, jnp.clip((batch_mean - mean.value) / sigma, -c.d_max, c.d_max), 0.0)
        x_hat = (x - batch_mean) / batch_sigma * jax.lax.stop_gradient(r) + jax.lax.stop_gradient(d)
        if not self.is_initializing():
            m = c.momentum
            mean.value = m * mean.value + (1.0 - m) * jax.lax.stop_gradient(batch_mean)
            var.value = m * var.value + (1.0 - m) * jax.lax.stop_gradient(batch_var)
            steps.value = steps.value + 1
        return x_hat * scale + bias


class RenormCriticMLP(nn.Module):
    """Q(s, a) as CrossQ's critic: BRN([obs, action]), then Dense -> ReLU -> BRN per hidden layer, then Dense(1)."""

    hidden_sizes: tuple[int, ...]
    renorm: BatchRenormConfig

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, train: bool) -> jax.Array:
        h = BatchRenorm(self.renorm)(jnp.concatenate([obs, action], axis=-1), train)
        for size in self.hidden_sizes:
            h = BatchRenorm(self.renorm)(jax.nn.relu(nn.Dense(size)(h)), train)
        return nn.Dense(1)(h)[..., 0]


class RenormTwinCritic(nn.Module):
    """`num_critics` CrossQ critics fused into one batched network (a leading critic axis on every parameter
    and statistic); returns [num_critics, ...] Q-values."""

    hidden_sizes: tuple[int, ...]
    renorm: BatchRenormConfig
    num_critics: int = 2

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, train: bool) -> jax.Array:
        ensemble = nn.vmap(RenormCriticMLP, variable_axes={"params": 0, "batch_stats": 0},
                           split_rngs={"params": True}, in_axes=None, out_axes=0, axis_size=self.num_critics)
        return ensemble(self.hidden_sizes, self.renorm)(obs, action, train)


@flax.struct.dataclass
class CrossQState:
    actor: Any
    critic: Any  # the critics' parameters
    critic_stats: Any  # their batch renormalization statistics (running mean, variance, training calls)
    actor_opt: Any
    critic_opt: Any


def make_crossq(config: ActorCriticConfig, obs_size: int, action_size: int) -> ActorCritic:
    policy = PolicyNetwork(config.policy_spec, obs_size, action_size)
    critic = RenormTwinCritic(config.critic_hidden, config.crossq.renorm)
    q1 = RenormTwinCritic(config.critic_hidden, config.crossq.renorm, num_critics=1)  # critic 0, for the actor
    adam = lambda lr: optax.adam(lr, b1=config.crossq.adam_b1, b2=config.crossq.adam_b2)  # noqa: E731
    actor_tx, critic_tx = adam(config.actor_lr), adam(config.critic_lr)

    def init(key: jax.Array) -> CrossQState:
        k_actor, k_critic = jax.random.split(key)
        actor = policy.init(k_actor)
        variables = critic.init(k_critic, jnp.zeros((1, obs_size)), jnp.zeros((1, action_size)), train=False)
        return CrossQState(actor, variables["params"], variables["batch_stats"], actor_tx.init(actor),
                           critic_tx.init(variables["params"]))

    def critic_loss(critic_params, state: CrossQState, batch: Batch, key: jax.Array):
        noise = jnp.clip(config.policy_noise * jax.random.normal(key, batch.actions.shape),
                         -config.noise_clip, config.noise_clip)
        next_actions = jnp.clip(policy.act(state.actor, batch.next_obs) + noise, -1.0, 1.0)
        joint, updates = critic.apply({"params": critic_params, "batch_stats": state.critic_stats},
                                      jnp.concatenate([batch.obs, batch.next_obs]),
                                      jnp.concatenate([batch.actions, next_actions]), train=True,
                                      mutable=["batch_stats"])
        q, next_q = jnp.split(joint, 2, axis=1)  # [2, N] each
        target = jax.lax.stop_gradient(batch.rewards + config.discount * (1.0 - batch.terminations)
                                       * jnp.min(next_q, axis=0))
        return 0.5 * jnp.sum(jnp.mean(jnp.square(q - target), axis=1)), updates["batch_stats"]

    def update_critic(state: CrossQState, batch: Batch, key: jax.Array) -> tuple[CrossQState, dict]:
        (loss, stats), grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic, state, batch, key)
        updates, critic_opt = critic_tx.update(grads, state.critic_opt)
        return state.replace(critic=optax.apply_updates(state.critic, updates), critic_stats=stats,
                             critic_opt=critic_opt), {"critic_loss": loss}

    def pg_loss(actor_params, state: CrossQState, batch: Batch, key: jax.Array | None = None) -> jax.Array:
        first = first_critic({"params": state.critic, "batch_stats": state.critic_stats})
        return -jnp.mean(q1.apply(first, batch.obs, policy.act(actor_params, batch.obs), train=False)[0])

    def update_actor(state: CrossQState, batch: Batch, key: jax.Array) -> tuple[CrossQState, dict]:
        loss, grads = jax.value_and_grad(pg_loss)(state.actor, state, batch)
        updates, actor_opt = actor_tx.update(grads, state.actor_opt)
        return state.replace(actor=optax.apply_updates(state.actor, updates), actor_opt=actor_opt), {
            "actor_loss": loss}

    def q_values(state: CrossQState, obs: jax.Array, actions: jax.Array) -> jax.Array:
        return critic.apply({"params": state.critic, "batch_stats": state.critic_stats}, obs, actions, train=False)

    return ActorCritic("crossq", policy, init, update_critic, update_actor, pg_loss, q_values)
