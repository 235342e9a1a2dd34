"""MJX locomotion tasks with feet-contact descriptors: ant_uni, halfcheetah_uni, humanoid_uni, ...

Each task is a pure functional environment over `mjx.Data`: `reset(key) -> data`, `step(data, action) ->
(data, StepOutput)`. Models are brax's MJX-ready MJCF files (`brax/envs/assets/*.xml`), read at run time
from the installed package; brax itself is never imported. Rewards and terminations follow brax's
environments of the same names (the ones QDax builds its `*_uni` tasks on):

    reward = w_fwd * forward velocity + healthy bonus - w_ctrl * |action|^2

and the descriptor is the fraction of (alive) steps each foot touches the floor.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib.util
import io
import logging
import os
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()) as _mjx_import_output:  # its optional Warp backend prints
    from mujoco import mjx  # "Failed to import warp" when Warp is not installed; we use the JAX backend
logging.getLogger(__name__).debug("mujoco.mjx import: %s", _mjx_import_output.getvalue().strip())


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

    def apply(self, model: mujoco.MjModel) -> None:
        model.opt.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}[self.solver]
        model.opt.iterations = self.iterations
        model.opt.ls_iterations = self.ls_iterations
        if self.eulerdamp:
            model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
        else:
            model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """A locomotion task: its model file, feet, reward weights and termination."""

    name: str
    model_file: str
    feet: tuple[str, ...]
    frame_skip: int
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


TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec(
            name="ant_uni", model_file="ant.xml",
            feet=("left_foot_geom", "right_foot_geom", "third_foot_geom", "fourth_foot_geom"),
            frame_skip=5, forward_reward_weight=1.0, ctrl_cost_weight=0.5, reset_noise_scale=0.1,
            healthy_reward=1.0, healthy_z_range=(0.2, 1.0),
            reward_offset=3.24,
        ),
        TaskSpec(
            name="halfcheetah_uni", model_file="half_cheetah.xml", feet=("bfoot", "ffoot"),
            frame_skip=5, forward_reward_weight=1.0, ctrl_cost_weight=0.1, reset_noise_scale=0.1,
            planar=True,
            reward_offset=9.231,
        ),
        TaskSpec(
            name="humanoid_uni", model_file="humanoid.xml", feet=("left_foot", "right_foot"),
            frame_skip=5, forward_reward_weight=1.25, ctrl_cost_weight=0.1, reset_noise_scale=1e-2,
            healthy_reward=5.0, healthy_z_range=(1.0, 2.0), com_velocity=True, humanoid_observation=True,
            uniform_qvel_noise=True,
            reward_offset=0.0,
        ),
        TaskSpec(
            name="walker2d_uni", model_file="walker2d.xml", feet=("foot_geom", "foot_left_geom"),
            frame_skip=4, forward_reward_weight=1.0, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3,
            healthy_reward=1.0, healthy_z_range=(0.8, 2.0), healthy_angle_range=(-1.0, 1.0),
            planar=True, qvel_clip=10.0, uniform_qvel_noise=True,
            reward_offset=1.413,
        ),
        TaskSpec(
            name="hopper_uni", model_file="hopper.xml", feet=("foot_geom",),
            frame_skip=4, forward_reward_weight=1.0, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3,
            healthy_reward=1.0, healthy_z_range=(0.7, float("inf")), healthy_angle_range=(-0.2, 0.2),
            healthy_state_bound=100.0, planar=True, qvel_clip=10.0, uniform_qvel_noise=True,
            reward_offset=0.9,
        ),
    )
}


def model_path(model_file: str) -> str:
    """Path of an MJCF file shipped in brax's `envs/assets` (located without importing brax)."""
    spec = importlib.util.find_spec("brax")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the task models come from the 'brax' package, which is not installed")
    path = os.path.join(spec.submodule_search_locations[0], "envs", "assets", model_file)
    if not os.path.exists(path):
        raise FileNotFoundError(f"model file {model_file!r} not found in brax's assets ({path})")
    return path


class StepOutput(NamedTuple):
    """What one environment step reports besides the new state."""

    obs: jax.Array  # [O] observation after the step
    reward: jax.Array  # []
    terminated: jax.Array  # [] bool: the robot fell (only for tasks that terminate)
    feet_contact: jax.Array  # [F] bool: foot f touches the floor


class Task:
    """A loaded task: the MuJoCo model, its MJX copy and the pure reset/step/observe functions."""

    def __init__(self, spec: TaskSpec, solver: SolverSettings = SolverSettings()):
        self.spec = spec
        self.solver = solver
        self.mj_model = mujoco.MjModel.from_xml_path(model_path(spec.model_file))
        solver.apply(self.mj_model)
        self.model = mjx.put_model(self.mj_model)
        self.dt = float(self.mj_model.opt.timestep) * spec.frame_skip
        self.action_size = int(self.mj_model.nu)
        low, high = np.asarray(self.mj_model.actuator_ctrlrange, np.float32).T
        self._ctrl_offset, self._ctrl_scale = (high + low) / 2, (high - low) / 2
        self.foot_geoms = tuple(self._geom_id(name) for name in spec.feet)
        self.floor_geom = self._geom_id("floor")
        self._check_feet_collide_with_floor()
        # A planar root's z slider measures height from the torso's rest position, not from the floor.
        self._root_z_offset = float(self.mj_model.body_pos[1, 2]) if spec.planar else 0.0
        self.obs_size = int(jax.eval_shape(self.observe, mjx.make_data(self.model)).shape[0])

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def descriptor_size(self) -> int:
        return len(self.spec.feet)

    def _geom_id(self, name: str) -> int:
        gid = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if gid < 0:
            raise ValueError(f"task {self.name}: geom {name!r} not found in {self.spec.model_file}")
        return gid

    def _check_feet_collide_with_floor(self) -> None:
        m, floor = self.mj_model, self.floor_geom
        collides = [bool((m.geom_contype[f] & m.geom_conaffinity[floor]) or
                         (m.geom_contype[floor] & m.geom_conaffinity[f])) for f in self.foot_geoms]
        missing = [name for name, ok in zip(self.spec.feet, collides) if not ok]
        if missing:
            raise ValueError(f"task {self.name}: feet {missing} cannot touch the floor in the model")

    def solver_settings(self) -> dict:
        """The physics settings every result is recorded with."""
        opt = self.mj_model.opt
        return {
            **dataclasses.asdict(self.solver),
            "timestep": float(opt.timestep),
            "frame_skip": self.spec.frame_skip,
            "integrator": mujoco.mjtIntegrator(opt.integrator).name.removeprefix("mjINT_").lower(),
            "cone": mujoco.mjtCone(opt.cone).name.removeprefix("mjCONE_").lower(),
            "model_file": self.spec.model_file,
        }

    # ---- the pure functions ------------------------------------------------------------------

    def reset(self, key: jax.Array) -> mjx.Data:
        """Initial state: the model's qpos0 plus uniform noise, and small random joint velocities."""
        k_pos, k_vel = jax.random.split(key)
        s = self.spec.reset_noise_scale
        qpos = self.model.qpos0 + jax.random.uniform(k_pos, (self.model.nq,), minval=-s, maxval=s)
        if self.spec.uniform_qvel_noise:
            qvel = jax.random.uniform(k_vel, (self.model.nv,), minval=-s, maxval=s)
        else:
            qvel = s * jax.random.normal(k_vel, (self.model.nv,))
        data = mjx.make_data(self.model).replace(qpos=qpos, qvel=qvel)
        return mjx.forward(self.model, data)

    def step(self, data: mjx.Data, action: jax.Array, unroll: int = 1) -> tuple[mjx.Data, StepOutput]:
        """Apply `action` in [-1, 1]^A (rescaled to the actuators' control range) for `frame_skip` steps.

        `unroll` physics steps are fused into one loop iteration (a compile-time/speed trade-off only).
        """
        x_before = self._forward_position(data)
        data = data.replace(ctrl=self._ctrl_offset + self._ctrl_scale * action)
        data = jax.lax.fori_loop(0, self.spec.frame_skip, lambda _, d: mjx.step(self.model, d), data,
                                 unroll=unroll)
        forward_velocity = (self._forward_position(data) - x_before) / self.dt
        reward = (self.spec.forward_reward_weight * forward_velocity + self.spec.healthy_reward
                  - self.spec.ctrl_cost_weight * jnp.sum(jnp.square(action)))
        terminated = ~self.is_healthy(data) if self.spec.terminates else jnp.zeros((), bool)
        return data, StepOutput(self.observe(data), reward, terminated, self.feet_contact(data))

    def _forward_position(self, data: mjx.Data) -> jax.Array:
        return data.subtree_com[1, 0] if self.spec.com_velocity else data.qpos[0]

    def root_height(self, data: mjx.Data) -> jax.Array:
        return data.qpos[1] + self._root_z_offset if self.spec.planar else data.qpos[2]

    def is_healthy(self, data: mjx.Data) -> jax.Array:
        spec = self.spec
        z = self.root_height(data)
        healthy = (z > spec.healthy_z_range[0]) & (z < spec.healthy_z_range[1])
        if spec.healthy_angle_range is not None:
            angle = data.qpos[2]
            healthy &= (angle > spec.healthy_angle_range[0]) & (angle < spec.healthy_angle_range[1])
        if spec.healthy_state_bound is not None:
            state = jnp.concatenate([data.qpos[2:], data.qvel])
            healthy &= jnp.all(jnp.abs(state) < spec.healthy_state_bound)
        return healthy

    def observe(self, data: mjx.Data) -> jax.Array:
        """Joint positions without the root's horizontal position, joint velocities, (humanoid) com terms."""
        qpos = data.qpos[1:] if self.spec.planar else data.qpos[2:]
        qvel = data.qvel if self.spec.qvel_clip is None else jnp.clip(data.qvel, -self.spec.qvel_clip,
                                                                       self.spec.qvel_clip)
        parts = [qpos, qvel]
        if self.spec.humanoid_observation:
            parts += [data._impl.cinert[1:].ravel(), data.cvel[1:].ravel(), data.qfrc_actuator]
        return jnp.concatenate(parts).astype(jnp.float32)

    def feet_contact(self, data: mjx.Data) -> jax.Array:
        """[F] bool: foot f penetrates the floor (some foot-floor contact has negative distance).

        MJX fills contacts during a step's collision phase, so after `step` these are the contacts of the
        last physics sub-step's starting positions, as in brax and QDax.
        """
        contact = data._impl.contact
        touching = contact.dist < 0
        feet = jnp.asarray(self.foot_geoms)[:, None]
        pair = (((contact.geom1 == feet) & (contact.geom2 == self.floor_geom))
                | ((contact.geom2 == feet) & (contact.geom1 == self.floor_geom)))
        return jnp.any(pair & touching[None, :], axis=1)


def task_names() -> list[str]:
    return list(TASKS)


@functools.lru_cache(maxsize=None)
def make_task(name: str, solver: SolverSettings = SolverSettings()) -> Task:
    """The task called `name` (see `task_names()`), loaded once per process."""
    if name not in TASKS:
        raise ValueError(f"task must be one of {task_names()}, got {name!r}")
    return Task(TASKS[name], solver)
