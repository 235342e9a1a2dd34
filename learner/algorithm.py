"""The interface every actor-critic of the GAC framework implements, and its hyperparameters.

An `ActorCritic` is a bundle of pure functions over its own state PyTree (Optax-style):

    init(key) -> state
    update_critic(state, batch, key) -> (state, metrics)
    update_actor(state, batch, key) -> (state, metrics)
    pg_loss(actor_params, state, batch, key) -> scalar   # what a PG variation minimises (-Q, or SAC's)
    q_values(state, obs, actions) -> [num_critics, N]    # the critics, without dropout

`state.actor` holds the greedy actor's parameters, in the layout of `policy` (so it is a genotype).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import optax

from learner.networks import PolicyNetwork


@dataclasses.dataclass(frozen=True)
class ActorCritic:
    name: str
    policy: PolicyNetwork
    init: Callable[[Any], Any]
    update_critic: Callable[..., tuple[Any, dict]]
    update_actor: Callable[..., tuple[Any, dict]]
    pg_loss: Callable[..., Any]
    q_values: Callable[..., Any]



def target_critic_update(critic_loss: Callable[..., Any], critic_tx, tau: float) -> Callable[..., tuple[Any, dict]]:
    """The `update_critic` of an actor-critic with target critics (TD3's, SAC's, DroQ's): one optimizer step of
    `critic_loss(critic_params, state, batch, key)` on `state.critic`, then the targets' Polyak average at `tau`."""

    def update_critic(state, batch, key):
        loss, grads = jax.value_and_grad(critic_loss)(state.critic, state, batch, key)
        updates, critic_opt = critic_tx.update(grads, state.critic_opt)
        critic = optax.apply_updates(state.critic, updates)
        return state.replace(critic=critic, critic_opt=critic_opt,
                             target_critic=optax.incremental_update(critic, state.target_critic, tau)), {
            "critic_loss": loss}

    return update_critic
