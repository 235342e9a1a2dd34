"""Tasks: sizes, rewards and terminations by hand, feet contacts against MuJoCo's C engine and geometry."""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from evaluators.task_specs import TASKS
from evaluators.tasks import make_task, mjx, task_names


@dataclasses.dataclass(frozen=True)
class Reference:
    """A task's reward and termination, written out as brax's environment of the same name defines them.

    reward = forward_weight * (x after - x before) / dt + healthy_bonus - ctrl_weight * |action|^2, x the torso
    body's world x (`x.pos[0, 0]`), or the torso subtree's centre of mass for the humanoid; healthy: the torso
    body's world z (`x.pos[0, 2]`) inside z_range, the pitch `q[2]` inside angle_range, and every entry of
    concatenate(q[2:], qd) inside (-state_bound, state_bound). None: no such condition (no z range: no end).
    """

    forward_weight: float
    healthy_bonus: float
    ctrl_weight: float
    dt: float  # the model's timestep * brax's n_frames
    z_range: tuple[float, float] | None = None
    angle_range: tuple[float, float] | None = None
    state_bound: float | None = None
    com_velocity: bool = False


REFERENCE = {
    "ant_uni": Reference(1.0, 1.0, 0.5, 0.01 * 5, z_range=(0.2, 1.0)),
    "halfcheetah_uni": Reference(1.0, 0.0, 0.1, 0.01 * 5),
    "humanoid_uni": Reference(1.25, 5.0, 0.1, 0.003 * 5, z_range=(1.0, 2.0), com_velocity=True),
    "walker2d_uni": Reference(1.0, 1.0, 1e-3, 0.002 * 4, z_range=(0.8, 2.0), angle_range=(-1.0, 1.0)),
    "hopper_uni": Reference(1.0, 1.0, 1e-3, 0.002 * 4, z_range=(0.7, float("inf")), angle_range=(-0.2, 0.2),
                            state_bound=100.0),
}
TERMINATING = [name for name, ref in REFERENCE.items() if ref.z_range is not None]
STEPS = 40


def _reference_margin(ref: Reference, torso_z: float, qpos: np.ndarray, qvel: np.ndarray) -> float:
    """Signed distance to the nearest healthy bound: > 0 healthy, <= 0 not (brax's strict inequalities)."""
    margin = min(torso_z - ref.z_range[0], ref.z_range[1] - torso_z)
    if ref.angle_range is not None:
        margin = min(margin, qpos[2] - ref.angle_range[0], ref.angle_range[1] - qpos[2])
    if ref.state_bound is not None:
        margin = min(margin, ref.state_bound - np.abs(np.concatenate([qpos[2:], qvel])).max())
    return float(margin)


def _c_kinematics(task, qpos) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo C from qpos alone: the torso body's world position and its subtree's centre of mass."""
    m = task.mj_model
    data = mujoco.MjData(m)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(m, data)
    mujoco.mj_comPos(m, data)
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso")
    assert torso == 1
    return data.xpos[torso].copy(), data.subtree_com[torso].copy()


def _root_z_index(task) -> int:
    """The qpos entry that moves the whole robot vertically: a free joint's z, or the planar z slider."""
    m = task.mj_model
    if m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE:
        return int(m.jnt_qposadr[0]) + 2
    (j,) = [j for j in range(m.njnt) if m.jnt_bodyid[j] == 1 and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE
            and np.allclose(m.jnt_axis[j], [0, 0, 1])]
    return int(m.jnt_qposadr[j])


@functools.cache
def _mjx_probe(name: str):
    """Jitted, over a batch of STEPS states: MJX forward from (qpos, qvel), then the task's feet contacts and
    health (one compile per task serves every test below)."""
    task = make_task(name)

    @jax.jit
    @jax.vmap
    def probe(qpos, qvel):
        data = mjx.forward(task.model, mjx.make_data(task.model).replace(qpos=qpos, qvel=qvel))
        healthy = task.is_healthy(data) if task.spec.terminates else jnp.ones((), bool)
        return task.feet_contact(data), healthy

    return probe


def _probe(task, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[N, F] feet contacts and [N] health of N <= STEPS states (padded to the compiled batch)."""
    n = len(qpos)
    assert n <= STEPS
    pad = lambda x: np.concatenate([x, np.repeat(x[-1:], STEPS - n, axis=0)]).astype(np.float32)  # noqa: E731
    flags, healthy = jax.device_get(_mjx_probe(task.name)(pad(qpos), pad(qvel)))
    return flags[:n], healthy[:n]


def _to_numpy(data):
    return {"qpos": np.asarray(data.qpos), "qvel": np.asarray(data.qvel), "ctrl": np.asarray(data.ctrl)}


@functools.cache
def _substep(name: str):
    """One jitted MJX physics step of the task's model (collision and all forward quantities, then integration)."""
    task = make_task(name)
    return jax.jit(lambda data: mjx.step(task.model, data))


def _by_hand_up_to_last_substep(task, data, action: np.ndarray):
    """The state the step's last physics sub-step starts from: its control set from the actuators' ranges,
    then frame_skip - 1 sub-steps of mjx.step."""
    low, high = task.mj_model.actuator_ctrlrange.T
    data = data.replace(ctrl=jnp.asarray(low + (action + 1) / 2 * (high - low), jnp.float32))
    for _ in range(task.spec.frame_skip - 1):
        data = _substep(task.name)(data)
    return data


class Record(NamedTuple):
    before: dict
    action: np.ndarray
    after: dict
    out: object  # StepOutput, on the host
    data_before: object  # the full mjx.Data (warm start and all) the step started from
    data_after: object
    last_start: object  # the mjx.Data its last physics sub-step started from (by hand)


@pytest.fixture(scope="module", params=list(REFERENCE))
def trajectory(request):
    """A task and one random-action episode stepped by hand (the physics goes on after a fall)."""
    task = make_task(request.param)
    reset, step = jax.jit(task.reset), jax.jit(task.step)
    rng = np.random.default_rng(0)
    data = reset(jax.random.PRNGKey(0))
    records = []
    for _ in range(STEPS):
        action = rng.uniform(-1, 1, task.action_size).astype(np.float32)
        new_data, out = step(data, jnp.asarray(action))
        records.append(Record(_to_numpy(data), action, _to_numpy(new_data), jax.device_get(out), data, new_data,
                              _by_hand_up_to_last_substep(task, data, action)))
        data = new_data
    return task, records


def test_every_task_loads_with_consistent_sizes():
    assert set(REFERENCE) == set(task_names())
    for name in task_names():
        task = make_task(name)
        m = task.mj_model
        skipped = 1 if task.spec.planar else 2  # the root's horizontal position (and y for a free joint)
        extra = 10 * (m.nbody - 1) + 6 * (m.nbody - 1) + m.nv if task.spec.humanoid_observation else 0
        assert task.obs_size == m.nq - skipped + m.nv + extra
        assert task.action_size == m.nu
        assert task.descriptor_size == len(TASKS[name].feet)
        assert task.dt == pytest.approx(REFERENCE[name].dt)
        settings = task.solver_settings()
        assert settings["solver"] == "newton" and m.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
        assert m.opt.iterations == settings["iterations"] == 1
        assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP


def test_descriptor_sizes_are_the_feet():
    sizes = {"ant_uni": 4, "halfcheetah_uni": 2, "humanoid_uni": 2, "walker2d_uni": 2, "hopper_uni": 1}
    assert {name: make_task(name).descriptor_size for name in task_names()} == sizes


def test_reward_and_termination_by_hand(trajectory):
    """Positions from MuJoCo C's kinematics of each state's qpos (not from the task's own accessors).

    The torso's x and z are those of the state after the step (as brax's generalized pipeline, which
    recomputes x from q). The humanoid's centre of mass is where MJX leaves `subtree_com` after mjx.step, as
    brax's mjx pipeline would: at the positions the last physics sub-step started from (mjx.step computes its
    forward quantities, then integrates), and for the first step at the reset state's own positions.
    """
    task, records = trajectory
    ref = REFERENCE[task.name]
    low, high = task.mj_model.actuator_ctrlrange.T
    com_at = [records[0].before["qpos"]] + [np.asarray(r.last_start.qpos) for r in records]
    terminated = []
    for i, r in enumerate(records):
        np.testing.assert_allclose(r.after["ctrl"], low + (r.action + 1) / 2 * (high - low), rtol=1e-6, atol=1e-7)
        torso_before, torso_after = _c_kinematics(task, r.before["qpos"])[0], _c_kinematics(task, r.after["qpos"])[0]
        if ref.com_velocity:
            x_before, x_after = _c_kinematics(task, com_at[i])[1][0], _c_kinematics(task, com_at[i + 1])[1][0]
        else:
            x_before, x_after = torso_before[0], torso_after[0]
        expected = (ref.forward_weight * (x_after - x_before) / ref.dt + ref.healthy_bonus
                    - ref.ctrl_weight * np.sum(r.action.astype(np.float64) ** 2))
        np.testing.assert_allclose(r.out.reward, expected, rtol=1e-4, atol=1e-4, err_msg=f"step {i}")
        if ref.z_range is None:
            assert not r.out.terminated
        else:
            margin = _reference_margin(ref, torso_after[2], r.after["qpos"], r.after["qvel"])
            if abs(margin) > 1e-5:  # leave out a state on a bound (float32 rounding decides)
                assert bool(r.out.terminated) == (margin <= 0), f"step {i}: margin {margin}"
            terminated.append(margin <= 0)
        assert r.out.obs.shape == (task.obs_size,) and np.all(np.isfinite(r.out.obs))
    if ref.z_range is not None:  # the random actions topple them (or throw the ant up) within the 40 steps
        assert any(terminated) and not all(terminated), "the check needs healthy and fallen states"


@pytest.mark.parametrize("name", TERMINATING)
def test_is_healthy_just_inside_and_outside_each_bound(name):
    """States built at each healthy bound +- a little, their torso height set through MuJoCo C's kinematics."""
    task = make_task(name)
    ref, m = REFERENCE[name], task.mj_model
    base = task.init_qpos.astype(np.float64)
    z0 = _c_kinematics(task, base)[0][2]
    root_z = _root_z_index(task)
    zero = np.zeros(m.nv)

    def at_height(z):
        qpos = base.copy()
        qpos[root_z] += z - z0
        assert abs(_c_kinematics(task, qpos)[0][2] - z) < 1e-9
        return qpos

    cases = [("start pose", base, zero, True)]  # (label, qpos, qvel, healthy)
    eps = 1e-3
    for bound, inward in zip(ref.z_range, (1, -1)):
        if np.isfinite(bound):
            cases += [(f"z {bound} inside", at_height(bound + inward * eps), zero, True),
                      (f"z {bound} outside", at_height(bound - inward * eps), zero, False)]
    for bound, inward in zip(ref.angle_range or (), (1, -1)):
        for healthy, offset in ((True, inward * eps), (False, -inward * eps)):
            qpos = base.copy()
            qpos[2] = bound + offset
            cases.append((f"pitch {bound} {'inside' if healthy else 'outside'}", qpos, zero, healthy))
    if ref.state_bound is not None:
        for which, index in (("qpos", 3), ("qpos", m.nq - 1), ("qvel", 0), ("qvel", m.nv - 1)):
            for sign in (1, -1):
                for healthy, value in ((True, ref.state_bound - 0.01), (False, ref.state_bound + 0.01)):
                    qpos, qvel = base.copy(), zero.copy()
                    (qpos if which == "qpos" else qvel)[index] = sign * value
                    cases.append((f"{which}[{index}] = {sign * value}", qpos, qvel, healthy))
    labels, qpos, qvel, expected = zip(*cases)
    for label, q, v, healthy in cases:  # the labels agree with the written-out reference
        assert (_reference_margin(ref, _c_kinematics(task, q)[0][2], q, v) > 0) == healthy, label
    _, healthy = _probe(task, np.stack(qpos), np.stack(qvel))
    mismatched = [label for label, got, want in zip(labels, healthy, expected) if got != want]
    assert not mismatched, f"{name}: is_healthy wrong for {mismatched}"


def _c_engine_feet_contact(task, qpos, qvel) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo C: per foot, whether it touches the floor, and the smallest foot-floor distance."""
    data = mujoco.MjData(task.mj_model)
    data.qpos[:], data.qvel[:] = qpos, qvel
    mujoco.mj_forward(task.mj_model, data)
    touching = np.zeros(task.descriptor_size, bool)
    min_dist = np.full(task.descriptor_size, np.inf)
    for c in data.contact[: data.ncon]:
        for i, foot in enumerate(task.foot_geoms):
            if {int(c.geom1), int(c.geom2)} == {foot, task.floor_geom}:
                touching[i] |= c.dist < 0
                min_dist[i] = min(min_dist[i], c.dist)
    return touching, min_dist


def test_feet_contact_matches_c_engine_state_by_state(trajectory):
    """The two engines' trajectories drift apart, so each MJX state is replayed in C and compared."""
    task, records = trajectory
    qpos = np.stack([r.after["qpos"] for r in records])
    qvel = np.stack([r.after["qvel"] for r in records])
    flags, _ = _probe(task, qpos, qvel)
    compared = 0
    for i in range(len(qpos)):
        c_flags, c_dist = _c_engine_feet_contact(task, qpos[i], qvel[i])
        clear = np.abs(c_dist) > 1e-6  # leave out a foot exactly at the surface (float noise decides)
        np.testing.assert_array_equal(flags[i][clear], c_flags[clear], err_msg=f"state {i}")
        compared += int(clear.sum())
    assert compared >= 0.9 * flags.size
    assert flags.any(), "no foot ever touched the floor: the comparison would be vacuous"
    assert not flags.all(), "every foot always touched the floor: the comparison would be vacuous"


def _feet_lowest_z(task, qpos) -> np.ndarray:
    """[F] each foot geom's lowest world z, from its shape and MuJoCo C's kinematics (no collision code)."""
    m = task.mj_model
    data = mujoco.MjData(m)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(m, data)
    lowest = []
    for g in task.foot_geoms:
        radius, half_length = m.geom_size[g, :2]
        z = data.geom_xpos[g, 2]
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE:
            lowest.append(z - radius)
        elif m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            axis_z = data.geom_xmat[g].reshape(3, 3)[2, 2]  # the z component of the geom's own z axis
            lowest.append(z - half_length * abs(axis_z) - radius)
        else:
            raise AssertionError(f"{task.name}: foot geom {g} has type {m.geom_type[g]}, not a sphere or capsule")
    return np.array(lowest)


def _one_foot_down_poses(task, rng, depth=0.003, others=0.005, hover=(0.002, 0.05)) -> np.ndarray:
    """[F + len(hover), nq] poses: in row f only foot f's lowest point is `depth` below the floor (z = 0), every
    other foot at least `others` above it; in the last rows the lowest foot is `hover` above the floor."""
    m, feet = task.mj_model, task.descriptor_size
    root_z = _root_z_index(task)
    joints = 7 if m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE else 3  # the root's coordinates come first
    poses = []
    for f in list(range(feet)) + [None] * len(hover):
        for _ in range(1000):  # the start pose with random joint angles, until foot f is the lowest by a margin
            qpos = task.init_qpos.astype(np.float64)
            qpos[joints:] += rng.uniform(-0.5, 0.5, m.nq - joints)
            lowest = _feet_lowest_z(task, qpos)
            if f is None or feet == 1 or np.delete(lowest, f).min() - lowest[f] > depth + others:
                break
        else:
            raise AssertionError(f"{task.name}: no pose found with foot {f} the lowest")
        if f is None:
            height = hover[len(poses) - feet]
            qpos[root_z] += height - lowest.min()
            assert abs(_feet_lowest_z(task, qpos).min() - height) < 1e-9
        else:
            qpos[root_z] -= depth + lowest[f]
            lowest = _feet_lowest_z(task, qpos)
            assert abs(lowest[f] + depth) < 1e-9 and (np.delete(lowest, f) >= others - 1e-9).all()
        poses.append(qpos)
    return np.stack(poses)


@pytest.mark.parametrize("name", task_names())
def test_feet_contact_of_posed_states_from_geometry(name):
    """Each foot in turn 3 mm into the floor with the others >= 5 mm above it, then all 2 mm and 5 cm above
    the floor: exactly that foot, then none."""
    task = make_task(name)
    m = task.mj_model
    floor = mujoco.MjData(m)
    mujoco.mj_kinematics(m, floor)
    assert m.geom_type[task.floor_geom] == mujoco.mjtGeom.mjGEOM_PLANE
    np.testing.assert_allclose(floor.geom_xpos[task.floor_geom], 0, atol=1e-12)  # the plane z = 0, facing up
    np.testing.assert_allclose(floor.geom_xmat[task.floor_geom], np.eye(3).ravel(), atol=1e-12)
    poses = _one_foot_down_poses(task, np.random.default_rng(0))
    feet = task.descriptor_size
    expected = np.eye(len(poses), feet, dtype=bool)  # row f: foot f alone; the hovering rows: none
    for i, qpos in enumerate(poses):  # the geometry and MuJoCo C agree (a check of the construction)
        np.testing.assert_array_equal(_c_engine_feet_contact(task, qpos, np.zeros(m.nv))[0], expected[i])
    flags, _ = _probe(task, poses, np.zeros((len(poses), m.nv)))
    np.testing.assert_array_equal(flags, expected, err_msg=f"{name}: feet {task.spec.feet}")


def _foot_floor_distances(task, data) -> jax.Array:
    """[F] the smallest distance over each foot's floor contacts in `data`'s contact list."""
    contact = data._impl.contact
    feet = jnp.asarray(task.foot_geoms)[:, None]
    pair = (((contact.geom1 == feet) & (contact.geom2 == task.floor_geom))
            | ((contact.geom2 == feet) & (contact.geom1 == task.floor_geom)))
    return jnp.min(jnp.where(pair, contact.dist[None, :], jnp.inf), axis=1)


def test_feet_contact_after_a_step_are_those_of_the_last_substeps_start(trajectory):
    """`feet_contact` of a stepped state (what the descriptor averages over the states actions are taken in)
    are the contacts at the positions the last physics sub-step started from: frame_skip - 1 sub-steps by hand
    from the step's state and control, then collision there, give them; the step's final positions (one
    sub-step later) need not (on these trajectories the flags at the final positions differ at 1-7 of the 40
    steps, depending on the task)."""
    task, records = trajectory
    stored = jax.jit(lambda d: (task.feet_contact(d), _foot_floor_distances(task, d)))
    here = jax.jit(lambda d: stored(mjx.forward(task.model, d)))  # collision at d's own positions
    moved, flags = 0, []
    for i, r in enumerate(records):
        # The by-hand sub-steps are task.step's: one more lands where the step did.
        np.testing.assert_allclose(np.asarray(_substep(task.name)(r.last_start).qpos), r.after["qpos"],
                                   rtol=1e-5, atol=1e-5)
        start_flags, start_dist = jax.device_get(here(r.last_start))
        out_flags, out_dist = jax.device_get(stored(r.data_after))
        _, end_dist = jax.device_get(here(r.data_after))
        clear = np.abs(start_dist) > 1e-6  # a foot exactly at the surface: float noise decides
        np.testing.assert_array_equal(out_flags[clear], start_flags[clear], err_msg=f"step {i}")
        np.testing.assert_allclose(out_dist, start_dist, rtol=1e-5, atol=1e-6, err_msg=f"step {i}")
        moved += int(np.abs(end_dist - out_dist).max() > 1e-4)
        flags.append(out_flags)
    assert np.any(flags) and not np.all(flags), "contacts never change: the check would be vacuous"
    assert moved > len(records) // 2, "the contacts are those of the step's final positions"


@pytest.mark.parametrize("name", task_names())
def test_episodes_start_where_brax_starts_them(name):
    """brax (and QDax on top of it) resets to `sys.init_q`: the MJCF's custom `init_qpos` where there is one
    (the ant's: torso at z = 0.55, ankles at +-1 rad), else qpos0; plus uniform noise of the reset scale."""
    from brax.io import mjcf

    from evaluators.tasks import model_path

    task = make_task(name)
    brax_init = np.asarray(mjcf.load(model_path(task.spec.model_file)).init_q)
    np.testing.assert_allclose(task.init_qpos, brax_init, atol=1e-6)
    qpos = np.asarray(jax.jit(jax.vmap(task.reset))(jax.random.split(jax.random.PRNGKey(0), 8)).qpos)
    s = task.spec.reset_noise_scale
    free = task.mj_model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE  # its quaternion is normalized after the noise
    coords = np.r_[0:3, 7:task.mj_model.nq] if free else np.arange(task.mj_model.nq)
    offset = np.abs(qpos - brax_init)[:, coords]
    assert np.all(offset <= s + 1e-6) and offset.max() > s / 2  # the noise, of that scale
    if name == "ant_uni":
        assert brax_init[2] == pytest.approx(0.55)
        m = task.mj_model
        limited = [j for j in range(m.njnt) if m.jnt_limited[j] and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
        low, high = m.jnt_range[limited].T
        start = task.init_qpos[m.jnt_qposadr[limited]]
        assert len(limited) == 8 and np.all((low <= start) & (start <= high))  # qpos0 broke the ankles' limits


def test_the_task_tables_sizes_are_the_models():
    """The sizes the archive service and the checks before a run read from the table (without MuJoCo) are
    checked against the model whenever a task loads."""
    from evaluators.tasks import Task

    wrong = dataclasses.replace(TASKS["hopper_uni"], obs_size=12)
    with pytest.raises(ValueError, match=r"hopper_uni: its model gives \(obs_size, action_size\) = \(11, 3\), "
                                         r"the task table \(12, 3\)"):
        Task(wrong)
