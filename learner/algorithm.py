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
from typing import Any, Literal

from learner.networks import ACTIVATIONS, PolicyNetwork, PolicySpec

ALGORITHMS = ("td3", "sac", "droq")


@dataclasses.dataclass(frozen=True)
class ActorCriticConfig:
    """The paper's hyperparameter table (PGA-ME with TD3 / SAC / DroQ)."""

    algorithm: Literal["td3", "sac", "droq"] = "td3"
    discount: float = 0.99
    tau: float = 0.005
    critic_hidden: tuple[int, ...] = (256, 256)
    critic_lr: float = 3e-4
    actor_lr: float = 3e-4  # the greedy actor
    policy_noise: float = 0.2  # TD3 target policy smoothing
    noise_clip: float = 0.5
    alpha_init: float = 1.0  # SAC / DroQ entropy temperature, tuned towards -|A|
    alpha_lr: float = 3e-4
    dropout: float = 0.01  # DroQ critics
    policy_hidden: tuple[int, ...] = (64, 64)
    policy_activation: str = "relu"  # hidden layers of the policies (tanh: the option for other studies)

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {list(ALGORITHMS)}, got {self.algorithm!r}")
        if self.policy_activation not in ACTIVATIONS:
            raise ValueError(f"policy_activation must be one of {sorted(ACTIVATIONS)}, got {self.policy_activation!r}")
        for name in ("discount", "tau"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")

    @property
    def policy_spec(self) -> PolicySpec:
        """TD3 actors are deterministic (tanh head); SAC and DroQ actors are squashed Gaussians."""
        return PolicySpec(self.policy_hidden, self.policy_activation,
                          "deterministic" if self.algorithm == "td3" else "gaussian")


@dataclasses.dataclass(frozen=True)
class ActorCritic:
    name: str
    policy: PolicyNetwork
    init: Callable[[Any], Any]
    update_critic: Callable[..., tuple[Any, dict]]
    update_actor: Callable[..., tuple[Any, dict]]
    pg_loss: Callable[..., Any]
    q_values: Callable[..., Any]

