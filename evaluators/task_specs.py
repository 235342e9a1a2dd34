"""The task table: each locomotion task's model file, feet, reward weights and termination.

Plain data, importable without JAX or MuJoCo (the command line lists the tasks from it); the MJX
implementation is `evaluators.tasks`.
"""

from __future__ import annotations

import dataclasses
from typing import Literal


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """A locomotion task: its model file, feet, reward weights and termination."""

    name: str
    model_file: str
    feet: tuple[str, ...]
    frame_skip: int
    obs_size: int  # of the observation `evaluators.tasks.Task.observe` builds (checked when the model loads)
    action_size: int  # the model's actuators
    forward_reward_weight: float
    ctrl_cost_weight: float
    reset_noise_scale: float
    healthy_reward: float = 0.0
    healthy_z_range: tuple[float, float] | None = None  # root height bounds; None: the task never ends early
    healthy_angle_range: tuple[float, float] | None = None  # planar walkers: torso pitch bounds
    healthy_state_bound: float | None = None  # hopper: |qpos[2:]|, |qvel| below this
    planar: bool = False  # root joints are (x slider, z slider, pitch hinge) instead of a free joint
    com_velocity: bool = False  # forward velocity of the centre of mass (humanoid) instead of the root
    humanoid_observation: bool = False  # add com inertia, com velocity and actuator forces
    qvel_clip: float | None = None
    uniform_qvel_noise: bool = False  # reset qvel ~ U(-s, s) (humanoid) instead of s * N(0, 1)
    reward_offset: float = 0.0  # QDax's per-step reward offset: QD-score offset = reward_offset * T

    @property
    def terminates(self) -> bool:
        return self.healthy_z_range is not None

    @property
    def descriptor_size(self) -> int:
        """Feet-contact descriptors: one dimension per foot."""
        return len(self.feet)


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """MJX solver options applied over the model file's; chosen for MJX speed and recorded with results.

    On an H100 halfcheetah with its XML settings (4 iterations / 50 line-search) ran 12x slower than with
    Newton, 1 iteration, 4 line-search steps and Euler damping off.
    """

    solver: Literal["newton", "cg"] = "newton"
    iterations: int = 1
    ls_iterations: int = 4
    eulerdamp: bool = False

    def apply(self, model) -> None:
        """Set these options on a `mujoco.MjModel`."""
        import mujoco

        model.opt.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}[self.solver]
        model.opt.iterations = self.iterations
        model.opt.ls_iterations = self.ls_iterations
        if self.eulerdamp:
            model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
        else:
            model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)


TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec(
            name="ant_uni", model_file="ant.xml",
            feet=("left_foot_geom", "right_foot_geom", "third_foot_geom", "fourth_foot_geom"),
            frame_skip=5, obs_size=27, action_size=8,
            forward_reward_weight=1.0, ctrl_cost_weight=0.5, reset_noise_scale=0.1,
            healthy_reward=1.0, healthy_z_range=(0.2, 1.0),
            reward_offset=3.24,
        ),
        TaskSpec(
            name="halfcheetah_uni", model_file="half_cheetah.xml", feet=("bfoot", "ffoot"),
            frame_skip=5, obs_size=17, action_size=6,
            forward_reward_weight=1.0, ctrl_cost_weight=0.1, reset_noise_scale=0.1,
            planar=True,
            reward_offset=9.231,
        ),
        TaskSpec(
            name="humanoid_uni", model_file="humanoid.xml", feet=("left_foot", "right_foot"),
            frame_skip=5, obs_size=276, action_size=17,
            forward_reward_weight=1.25, ctrl_cost_weight=0.1, reset_noise_scale=1e-2,
            healthy_reward=5.0, healthy_z_range=(1.0, 2.0), com_velocity=True, humanoid_observation=True,
            uniform_qvel_noise=True,
            reward_offset=0.0,
        ),
        TaskSpec(
            name="walker2d_uni", model_file="walker2d.xml", feet=("foot_geom", "foot_left_geom"),
            frame_skip=4, obs_size=17, action_size=6,
            forward_reward_weight=1.0, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3,
            healthy_reward=1.0, healthy_z_range=(0.8, 2.0), healthy_angle_range=(-1.0, 1.0),
            planar=True, qvel_clip=10.0, uniform_qvel_noise=True,
            reward_offset=1.413,
        ),
        TaskSpec(
            name="hopper_uni", model_file="hopper.xml", feet=("foot_geom",),
            frame_skip=4, obs_size=11, action_size=3,
            forward_reward_weight=1.0, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3,
            healthy_reward=1.0, healthy_z_range=(0.7, float("inf")), healthy_angle_range=(-0.2, 0.2),
            healthy_state_bound=100.0, planar=True, qvel_clip=10.0, uniform_qvel_noise=True,
            reward_offset=0.9,
        ),
    )
}
