"""TD3 (Fujimoto et al. 2018) as a GAC actor-critic: the paper's "TD3 critic and policy update".

Critic (clipped double Q with target policy smoothing):
    a' = clip(pi_targ(s') + clip(eps, -c, c), -1, 1),  eps ~ N(0, sigma^2)
    y  = r + gamma * (1 - done) * min_i Q_targ_i(s', a')
    L_critic = sum_i mean_batch (Q_i(s, a) - y)^2
Actor (and PG variation):  L_actor = -mean_batch Q_1(s, pi(s))   (the first critic alone is computed)
Targets (as QDax's PGA-ME): the critics' theta_targ <- tau * theta + (1 - tau) * theta_targ after every critic
update, the actor's after every actor update. With `td3.target_actor = false` there is no target actor: a'
comes from the live pi (as CrossQ's). Adam's betas are `td3.adam_b1`, `td3.adam_b2` (0.9, 0.999).
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from learner.algorithm import ActorCritic, target_critic_update
from learner.config import ActorCriticConfig
from learner.networks import PolicyNetwork, TwinCritic, first_critic
from learner.replay import Batch


@flax.struct.dataclass
class TD3State:
    actor: Any
    critic: Any
    target_actor: Any
    target_critic: Any
    actor_opt: Any
    critic_opt: Any


def make_td3(config: ActorCriticConfig, obs_size: int, action_size: int) -> ActorCritic:
    policy = PolicyNetwork(config.policy_spec, obs_size, action_size)
    critic = TwinCritic(config.critic_hidden)
    q1 = TwinCritic(config.critic_hidden, num_critics=1)  # critic 0 alone, for the actor's loss
    own = config.td3
    adam = lambda lr: optax.adam(lr, b1=own.adam_b1, b2=own.adam_b2)  # noqa: E731
    actor_tx, critic_tx = adam(config.actor_lr), adam(config.critic_lr)

    def init(key: jax.Array) -> TD3State:
        k_actor, k_critic = jax.random.split(key)
        actor = policy.init(k_actor)
        critic_params = critic.init(k_critic, jnp.zeros((1, obs_size)), jnp.zeros((1, action_size)))
        copy = lambda tree: jax.tree.map(jnp.copy, tree)  # noqa: E731  (targets own their buffers: donation)
        return TD3State(actor, critic_params, copy(actor) if own.target_actor else None, copy(critic_params),
                        actor_tx.init(actor), critic_tx.init(critic_params))

    def critic_loss(critic_params, state: TD3State, batch: Batch, key: jax.Array) -> jax.Array:
        noise = jnp.clip(config.policy_noise * jax.random.normal(key, batch.actions.shape),
                         -config.noise_clip, config.noise_clip)
        acting = state.target_actor if own.target_actor else state.actor
        next_actions = jnp.clip(policy.act(acting, batch.next_obs) + noise, -1.0, 1.0)
        next_q = jnp.min(critic.apply(state.target_critic, batch.next_obs, next_actions), axis=0)
        target = jax.lax.stop_gradient(batch.rewards + config.discount * (1.0 - batch.terminations) * next_q)
        q = critic.apply(critic_params, batch.obs, batch.actions)  # [2, N]
        return jnp.sum(jnp.mean(jnp.square(q - target), axis=1))

    update_critic = target_critic_update(critic_loss, critic_tx, config.tau)

    def pg_loss(actor_params, state: TD3State, batch: Batch, key: jax.Array | None = None) -> jax.Array:
        return -jnp.mean(q1.apply(first_critic(state.critic), batch.obs, policy.act(actor_params, batch.obs))[0])

    def update_actor(state: TD3State, batch: Batch, key: jax.Array) -> tuple[TD3State, dict]:
        loss, grads = jax.value_and_grad(pg_loss)(state.actor, state, batch)
        updates, actor_opt = actor_tx.update(grads, state.actor_opt)
        actor = optax.apply_updates(state.actor, updates)
        target = optax.incremental_update(actor, state.target_actor, config.tau) if own.target_actor else None
        return state.replace(actor=actor, actor_opt=actor_opt, target_actor=target), {"actor_loss": loss}

    def q_values(state: TD3State, obs: jax.Array, actions: jax.Array) -> jax.Array:
        return critic.apply(state.critic, obs, actions)

    return ActorCritic("td3", policy, init, update_critic, update_actor, pg_loss, q_values)
