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

