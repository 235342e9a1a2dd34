"""MJX locomotion tasks with feet-contact descriptors: ant_uni, halfcheetah_uni, humanoid_uni, ...

Each task is a pure functional environment over `mjx.Data`: `reset(key) -> data`, `step(data, action) ->
(data, StepOutput)`. Models are brax's MJX-ready MJCF files (`brax/envs/assets/*.xml`), read at run time
from the installed package; brax itself is never imported. Rewards and terminations follow brax's
environments of the same names (the ones QDax builds its `*_uni` tasks on):

    reward = w_fwd * forward velocity + healthy bonus - w_ctrl * |action|^2

and the descriptor is the fraction of (alive) steps each foot touches the floor in the state the step starts
from. Episodes start where
brax's do: the model's `init_qpos` (a custom numeric of the MJCF; the ant's torso at z = 0.55 with its
ankles at +-1 rad) where it has one, else `qpos0`, plus the reset noise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import importlib.util
import io
import logging
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from evaluators.task_specs import TASKS, SolverSettings, TaskSpec

with contextlib.redirect_stdout(io.StringIO()) as _mjx_import_output:  # its optional Warp backend prints
    from mujoco import mjx  # "Failed to import warp" when Warp is not installed; we use the JAX backend
logging.getLogger(__name__).debug("mujoco.mjx import: %s", _mjx_import_output.getvalue().strip())


def model_path(model_file: str) -> str:
    """Path of an MJCF file shipped in brax's `envs/assets` (located without importing brax)."""
    spec = importlib.util.find_spec("brax")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the task models come from the 'brax' package, which is not installed")
    path = os.path.join(spec.submodule_search_locations[0], "envs", "assets", model_file)
    if not os.path.exists(path):
        raise FileNotFoundError(f"model file {model_file!r} not found in brax's assets ({path})")
    return path


@contextlib.contextmanager
def _compiler_warnings_logged():
    """MuJoCo's warnings (brax's half_cheetah.xml uses the deprecated `settotalmass`) to the log, at debug,
    instead of stderr and a MUJOCO_LOG.TXT in the working folder."""
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: logging.getLogger(__name__).debug("MuJoCo: %s", message))
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


class StepOutput(NamedTuple):
    """What one environment step reports besides the new state."""

    obs: jax.Array  # [O] observation after the step
    reward: jax.Array  # []
    terminated: jax.Array  # [] bool: the robot fell (only for tasks that terminate)


class Task:
    """A loaded task: the MuJoCo model, its MJX copy and the pure reset/step/observe functions."""

    def __init__(self, spec: TaskSpec, solver: SolverSettings = SolverSettings()):
        self.spec = spec
        self.solver = solver
        path = model_path(spec.model_file)
        with _compiler_warnings_logged():
            self.mj_model = mujoco.MjModel.from_xml_path(path)
        with open(path, "rb") as f:  # what fixes this task's programs (learner.runtime.programs)
            self.identity = f"{spec!r} {solver!r} model sha256 {hashlib.sha256(f.read()).hexdigest()}"
        solver.apply(self.mj_model)
        self.model = mjx.put_model(self.mj_model)
        self.dt = float(self.mj_model.opt.timestep) * spec.frame_skip
        self.action_size = spec.action_size
        low, high = np.asarray(self.mj_model.actuator_ctrlrange, np.float32).T
        self._ctrl_offset, self._ctrl_scale = (high + low) / 2, (high - low) / 2
        self.init_qpos = self._init_qpos()
        self.foot_geoms = tuple(self._geom_id(name) for name in spec.feet)
        self.floor_geom = self._geom_id("floor")
        self._check_feet_collide_with_floor()
        # A planar root's z slider measures height from the torso's rest position, not from the floor.
        self._root_z_offset = float(self.mj_model.body_pos[1, 2]) if spec.planar else 0.0
        self.obs_size = spec.obs_size
        built = (int(jax.eval_shape(self.observe, mjx.make_data(self.model)).shape[0]), int(self.mj_model.nu))
        if built != (spec.obs_size, spec.action_size):
            raise ValueError(f"task {spec.name}: its model gives (obs_size, action_size) = {built}, the task table "
                             f"({spec.obs_size}, {spec.action_size})")

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def descriptor_size(self) -> int:
        return self.spec.descriptor_size

    def _geom_id(self, name: str) -> int:
        gid = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if gid < 0:
            raise ValueError(f"task {self.name}: geom {name!r} not found in {self.spec.model_file}")
        return gid

    def _init_qpos(self) -> np.ndarray:
        """The starting pose brax uses: the MJCF's custom numeric `init_qpos` if it has one, else qpos0."""
        m = self.mj_model
        i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, "init_qpos")
        if i < 0:
            return np.array(m.qpos0, np.float32)
        adr, size = int(m.numeric_adr[i]), int(m.numeric_size[i])
        if size != m.nq:
            raise ValueError(f"task {self.name}: init_qpos in {self.spec.model_file} has {size} values, nq is {m.nq}")
        return np.array(m.numeric_data[adr:adr + size], np.float32)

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
        """Initial state: `init_qpos` plus uniform noise, and small random joint velocities (as brax)."""
        k_pos, k_vel = jax.random.split(key)
        s = self.spec.reset_noise_scale
        qpos = jnp.asarray(self.init_qpos) + jax.random.uniform(k_pos, (self.model.nq,), minval=-s, maxval=s)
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
        return data, StepOutput(self.observe(data), reward, terminated)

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
        last physics sub-step's starting positions, and after `reset` those of the start state, as in brax
        and QDax (whose descriptor averages them over the states the actions are taken in).
        """
        contact = data._impl.contact
        touching = contact.dist < 0
        feet = jnp.asarray(self.foot_geoms)[:, None]
        pair = (((contact.geom1 == feet) & (contact.geom2 == self.floor_geom))
                | ((contact.geom2 == feet) & (contact.geom1 == self.floor_geom)))
        return jnp.any(pair & touching[None, :], axis=1)


def task_names() -> list[str]:
    return list(TASKS)


@functools.cache
def make_task(name: str, solver: SolverSettings = SolverSettings()) -> Task:
    """The task called `name` (see `task_names()`), loaded once per process."""
    if name not in TASKS:
        raise ValueError(f"task must be one of {task_names()}, got {name!r}")
    return Task(TASKS[name], solver)
