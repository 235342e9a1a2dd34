"""SAC (Haarnoja et al. 2018, automatic temperature) and DroQ (Hiraoka et al. 2022) as GAC actor-critics.

The paper's "SAC critic and policy update"; DroQ is SAC whose critics have dropout and layer
normalization (Dense -> Dropout -> LayerNorm -> ReLU), meant for a high G_critic.

    a ~ pi(.|s) = tanh(mu(s) + sigma(s) * eps),  log pi(a|s) with the tanh correction
    y = r + gamma * (1 - done) * (min_i Q_targ_i(s', a') - alpha * log pi(a'|s')),  a' ~ pi(.|s')
    L_critic = sum_i mean_batch (Q_i(s, a) - y)^2;   theta_targ <- tau theta + (1 - tau) theta_targ
    L_actor  = mean_batch (alpha * log pi(a|s) - min_i Q_i(s, a))      (also the PG-variation loss)
    L_alpha  = -mean_batch log(alpha) * (log pi(a|s) + target_entropy),  target_entropy = -|A|
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from learner.algorithm import ActorCritic, target_critic_update
from learner.config import ActorCriticConfig
from learner.networks import PolicyNetwork, TwinCritic
from learner.replay import Batch


@flax.struct.dataclass
class SACState:
    actor: Any
    critic: Any
    target_critic: Any
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any


def sample_action(policy: PolicyNetwork, params, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A squashed-Gaussian action and its log-probability (with the tanh change of variables).

    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), exact in float32 however wide the policy (as brax's
    and QDax's tanh bijector), where log(1 - tanh(u)^2 + 1e-6) saturates at log(1e-6) for |u| > 7.
    """
    mean, log_std = policy.module.apply(params, obs)
    eps = jax.random.normal(key, mean.shape)
    pre_tanh = mean + jnp.exp(log_std) * eps
    log_prob = jnp.sum(-0.5 * jnp.square(eps) - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)
    log_prob -= jnp.sum(2.0 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh)), axis=-1)
    return jnp.tanh(pre_tanh), log_prob


def make_sac(config: ActorCriticConfig, obs_size: int, action_size: int) -> ActorCritic:
    droq = config.algorithm == "droq"
    policy = PolicyNetwork(config.policy_spec, obs_size, action_size)
    critic = TwinCritic(config.critic_hidden, dropout_rate=config.dropout if droq else 0.0, layer_norm=droq)
    critic_deterministic = not droq  # DroQ keeps its critics' dropout on in every update
    actor_tx, critic_tx = optax.adam(config.actor_lr), optax.adam(config.critic_lr)
    alpha_tx = optax.adam(config.alpha_lr)
    target_entropy = -float(action_size)

    def q_values(params, obs, actions, key):
        return critic.apply(params, obs, actions, deterministic=critic_deterministic, rngs={"dropout": key})

    def init(key: jax.Array) -> SACState:
        k_actor, k_critic, k_dropout = jax.random.split(key, 3)
        actor = policy.init(k_actor)
        critic_params = critic.init({"params": k_critic, "dropout": k_dropout}, jnp.zeros((1, obs_size)),
                                    jnp.zeros((1, action_size)))
        log_alpha = jnp.log(jnp.asarray(config.alpha_init, jnp.float32))
        target = jax.tree.map(jnp.copy, critic_params)  # its own buffers, so the state can be donated
        return SACState(actor, critic_params, target, log_alpha, actor_tx.init(actor),
                        critic_tx.init(critic_params), alpha_tx.init(log_alpha))

    def critic_loss(critic_params, state: SACState, batch: Batch, key: jax.Array) -> jax.Array:
        k_action, k_target, k_q = jax.random.split(key, 3)
        next_actions, next_log_prob = sample_action(policy, state.actor, batch.next_obs, k_action)
        next_q = jnp.min(q_values(state.target_critic, batch.next_obs, next_actions, k_target), axis=0)
        soft_q = next_q - jnp.exp(state.log_alpha) * next_log_prob
        target = jax.lax.stop_gradient(batch.rewards + config.discount * (1.0 - batch.terminations) * soft_q)
        q = q_values(critic_params, batch.obs, batch.actions, k_q)
        return jnp.sum(jnp.mean(jnp.square(q - target), axis=1))

    update_critic = target_critic_update(critic_loss, critic_tx, config.tau)

    def actor_terms(actor_params, state: SACState, batch: Batch, key: jax.Array):
        k_action, k_q = jax.random.split(key)
        actions, log_prob = sample_action(policy, actor_params, batch.obs, k_action)
        q = jnp.min(q_values(state.critic, batch.obs, actions, k_q), axis=0)
        return jnp.mean(jnp.exp(state.log_alpha) * log_prob - q), log_prob

    def pg_loss(actor_params, state: SACState, batch: Batch, key: jax.Array) -> jax.Array:
        return actor_terms(actor_params, state, batch, key)[0]

    def alpha_loss(log_alpha, log_prob):
        return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))

    def update_actor(state: SACState, batch: Batch, key: jax.Array) -> tuple[SACState, dict]:
        (loss, log_prob), grads = jax.value_and_grad(actor_terms, has_aux=True)(state.actor, state, batch, key)
        updates, actor_opt = actor_tx.update(grads, state.actor_opt)
        a_loss, a_grad = jax.value_and_grad(alpha_loss)(state.log_alpha, log_prob)
        a_updates, alpha_opt = alpha_tx.update(a_grad, state.alpha_opt)
        return state.replace(actor=optax.apply_updates(state.actor, updates), actor_opt=actor_opt,
                             log_alpha=optax.apply_updates(state.log_alpha, a_updates), alpha_opt=alpha_opt), {
            "actor_loss": loss, "alpha": jnp.exp(state.log_alpha), "entropy": -jnp.mean(log_prob)}

    def deterministic_q(state: SACState, obs: jax.Array, actions: jax.Array) -> jax.Array:
        return critic.apply(state.critic, obs, actions)

    return ActorCritic(config.algorithm, policy, init, update_critic, update_actor, pg_loss, deterministic_q)
