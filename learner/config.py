"""The learner's configuration, importable without JAX: the policy's definition, the actor-critic's and the
learner's hyperparameters (the paper's table) and the single-policy trainer's.

A run's config (`services.common.config`), the archive service and the command line read these without
loading JAX, Flax or MuJoCo; the modules that build networks and programs import them from here.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

ACTIVATION_NAMES = ("tanh", "relu", "elu")  # of the policies' hidden layers (learner.networks.ACTIVATIONS)


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """What a client needs to rebuild a policy from a genotype (travels with the archive's metadata)."""

    hidden_sizes: tuple[int, ...] = (64, 64)
    activation: str = "relu"  # of the hidden layers (QDax's MLP default, the paper's implementation)
    head: Literal["deterministic", "gaussian"] = "deterministic"

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATION_NAMES:
            raise ValueError(f"activation must be one of {sorted(ACTIVATION_NAMES)}, got {self.activation!r}")
        if self.head not in ("deterministic", "gaussian"):
            raise ValueError(f"head must be 'deterministic' or 'gaussian', got {self.head!r}")
        if not self.hidden_sizes or any(int(h) <= 0 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive integers, got {self.hidden_sizes!r}")
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))

    def to_dict(self) -> dict:
        return {"hidden_sizes": list(self.hidden_sizes), "activation": self.activation, "head": self.head}

    @classmethod
    def from_dict(cls, d: dict) -> PolicySpec:
        return cls(hidden_sizes=tuple(d["hidden_sizes"]), activation=d["activation"], head=d["head"])


def genotype_size(spec: PolicySpec, obs_size: int, action_size: int) -> int:
    """The length of a genotype of this policy: its dense layers' weights and biases (a Gaussian head has two
    output layers, the mean's and the log-std's), as `learner.networks.PolicyNetwork.genotype_size` counts."""
    sizes = [obs_size, *spec.hidden_sizes]
    torso = sum(n_in * n_out + n_out for n_in, n_out in zip(sizes, sizes[1:]))
    heads = 2 if spec.head == "gaussian" else 1
    return torso + heads * (sizes[-1] * action_size + action_size)


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """What the configs know of an actor-critic module (its code is registered in `learner.gac.MODULES`): its
    actor's policy head and the fields of `ActorCriticConfig` that it reads and some other module does not."""

    policy_head: Literal["deterministic", "gaussian"]
    own_fields: tuple[str, ...] = ()


# The registry of actor-critic modules, by the name `learner.actor_critic.algorithm` takes (docs/extending.md).
ALGORITHMS: dict[str, Algorithm] = {
    "td3": Algorithm("deterministic", ("tau", "policy_noise", "noise_clip", "td3")),
    "sac": Algorithm("gaussian", ("tau", "alpha_init", "alpha_lr")),
    "droq": Algorithm("gaussian", ("tau", "alpha_init", "alpha_lr", "dropout")),
    "crossq": Algorithm("deterministic", ("policy_noise", "noise_clip", "crossq")),  # no target networks: no tau
}


@dataclasses.dataclass(frozen=True)
class BatchRenormConfig:
    """Batch renormalization (Ioffe 2017) as CrossQ's critics use it: the running statistics' momentum, the
    training calls of plain batch normalization before renormalising (`warmup_steps`), the bounds of the
    correction (r in [1/r_max, r_max], d in [-d_max, d_max]) and the variance's epsilon."""

    momentum: float = 0.99
    warmup_steps: int = 100_000
    r_max: float = 3.0
    d_max: float = 5.0
    epsilon: float = 1e-3

    def __post_init__(self) -> None:
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError(f"momentum must be in [0, 1), got {self.momentum}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.r_max < 1.0 or self.d_max < 0.0 or self.epsilon <= 0.0:
            raise ValueError(f"r_max must be >= 1, d_max >= 0 and epsilon > 0, got {self.r_max}, {self.d_max}, "
                             f"{self.epsilon}")


@dataclasses.dataclass(frozen=True)
class CrossQConfig:
    """CrossQ's own settings (`learner/crossq.py`): its critics' batch renormalization and its Adam betas (the
    paper's b1 = 0.5 for the actor and the critics; its learning rates and critic width are the preset's)."""

    renorm: BatchRenormConfig = BatchRenormConfig()
    adam_b1: float = 0.5
    adam_b2: float = 0.999

    def __post_init__(self) -> None:
        for name in ("adam_b1", "adam_b2"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class TD3Config:
    """TD3's own settings (`learner/td3.py`): Adam's betas for the actor and the critics (PG variation's Adam
    keeps optax's, b1 0.9), and whether the critics' target actions come from a target actor (TD3's, updated by
    tau) or from the live actor (CrossQ's way: b1 = 0.5 and `target_actor = false` with lr 1e-3 make the
    control that isolates CrossQ's critic, docs/crossq.md)."""

    adam_b1: float = 0.9
    adam_b2: float = 0.999
    target_actor: bool = True

    def __post_init__(self) -> None:
        for name in ("adam_b1", "adam_b2"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class ActorCriticConfig:
    """The paper's hyperparameter table (PGA-ME with TD3 / SAC / DroQ), and each module's own settings."""

    algorithm: str = "td3"  # a key of ALGORITHMS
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
    td3: TD3Config = TD3Config()
    crossq: CrossQConfig = CrossQConfig()

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {list(ALGORITHMS)}, got {self.algorithm!r}")
        if self.policy_activation not in ACTIVATION_NAMES:
            raise ValueError(f"policy_activation must be one of {sorted(ACTIVATION_NAMES)}, "
                             f"got {self.policy_activation!r}")
        for name in ("discount", "tau"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")

    @property
    def policy_spec(self) -> PolicySpec:
        """The policies' definition, with the algorithm's head: deterministic (tanh) for TD3 and CrossQ, a
        squashed Gaussian for SAC and DroQ."""
        return PolicySpec(self.policy_hidden, self.policy_activation, ALGORITHMS[self.algorithm].policy_head)

    @property
    def unused_fields(self) -> frozenset[str]:
        """The fields only other algorithms read."""
        others = {f for name, a in ALGORITHMS.items() if name != self.algorithm for f in a.own_fields}
        return frozenset(others - set(ALGORITHMS[self.algorithm].own_fields))


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """The learner's part of the paper's hyperparameter table; G=150, G_critic=2 recovers PGA-ME's 300."""

    actor_critic: ActorCriticConfig = ActorCriticConfig()
    num_loops: int = 150  # G
    # 0: G loops every generation, whatever its batch (QDax's fixed budget); N > 0: G loops per N evaluations,
    # round(G x B / N) a generation of B (the paper's G of B = N, kept at another batch size): `for_batch`
    loops_batch: int = 0
    critic_steps: int = 2  # G_critic
    actor_steps: int = 1  # G_actor
    pg_steps: int = 100  # G_PG
    pg_lr: float = 1e-3
    minibatch_size: int = 256  # transitions per critic or actor update (B, `batch_size`, is offspring)
    replay_capacity: int = 1_000_000
    unroll: int = 5  # unrolling of the critic-step scan (speed only: H100, TD3 ant, 10 steps a loop: 22.4k vs 16.9k/s)

    def __post_init__(self) -> None:
        for name in ("num_loops", "loops_batch", "critic_steps", "actor_steps", "pg_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.minibatch_size < 1 or self.replay_capacity < 1:
            raise ValueError("minibatch_size and replay_capacity must be >= 1")

    def for_batch(self, batch_size: int) -> LearnerConfig:
        """This config with `num_loops` the loops of a generation of `batch_size` offspring (`loops_batch`)."""
        if not self.loops_batch:
            return self
        return dataclasses.replace(self, num_loops=round(self.num_loops * batch_size / self.loops_batch),
                                   loops_batch=0)


@dataclasses.dataclass(frozen=True)
class SinglePolicyConfig:
    warmup_steps: int = 100  # env steps (per env) of uniform random actions before learning
    exploration_noise: float = 0.1  # TD3: Gaussian noise on the deterministic action
    critic_updates_per_transition: float = 1.0  # the update-to-data ratio (TD3, SAC: 1; DroQ: 20)
    policy_delay: int = 2  # critic updates per actor update (TD3: 2; SAC: 1; DroQ: 20, one per transition)

    def __post_init__(self) -> None:
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.policy_delay < 1:
            raise ValueError(f"policy_delay must be >= 1, got {self.policy_delay}")
        if not self.critic_updates_per_transition > 0:
            raise ValueError(f"critic_updates_per_transition must be > 0, got {self.critic_updates_per_transition}")

    def loops_per_env_step(self, num_envs: int) -> int:
        """G of the `train()` after each step of `num_envs` environments (a ValueError if not whole)."""
        critic_updates = self.critic_updates_per_transition * num_envs
        loops = critic_updates / self.policy_delay
        if critic_updates != round(critic_updates) or loops != round(loops) or loops < 1:
            raise ValueError(
                f"critic_updates_per_transition x environments = {self.critic_updates_per_transition:g} x {num_envs} "
                f"= {critic_updates:g} critic updates per env step, which must be a whole, non-zero multiple of "
                f"policy_delay ({self.policy_delay})")
        return int(round(loops))
