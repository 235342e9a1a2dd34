"""`gacqd replay`: roll out one elite of an archive, print its return and descriptor, render it to a GIF.

The elite comes from a run directory (its archive store, read without writing anything, so it is safe
while a server still appends to it) or from a running archive service (`ArchiveClient`).

**Exact replays.** An evaluation is a pure function of the genotype, its per-policy key, the run's start key
(the archive's `start_key`: the one start state of every evaluation of the run; none where each evaluation
started from its own key's state) and where it ran: the size of the evaluator's batch and its slot in it (XLA
computes a slot of a vmapped batch the same way every time, but not every slot, nor every batch size, the
same way), on the same kind of device. The coordinator records the key and the slot of every elite
(`eval_key`, `eval_slot`), and `replay(elite)` rolls it out again from that start under that key, in that
slot of a batch of that size: the return and descriptor are the stored fitness and descriptor, bit for bit,
on the kind of device the run evaluated on. A `seed` (key `jax.random.PRNGKey(seed)`) or an explicit `key`
instead replays another episode, from the random start state that key draws, in a batch of one.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys

import numpy as np

from archive_store.archive import Archive
from archive_store.journal import read_records
from archive_store.serialization import unpack_trusted
from archive_store.store import ArchiveStore
from archive_store.tessellation import Tessellation

DEFAULT_WIDTH, DEFAULT_HEIGHT = 320, 240


@dataclasses.dataclass(eq=False)
class Elite:
    """One elite and what it takes to run it again."""

    genotype: np.ndarray  # [G] float32
    cell: int
    id: int
    fitness: float  # as stored in the archive
    descriptor: np.ndarray  # [D] float32, as stored (clipped to the tessellation's bounds)
    task: str
    episode_length: int
    policy: dict  # a PolicySpec dict
    solver: dict | None = None  # SolverSettings fields, where the archive's info records them
    source: str = ""
    stochastic: bool = False  # evaluated by sampling its actions (the archive's info)
    eval_key: np.ndarray | None = None  # [2] uint32: the per-policy key it was evaluated with, if recorded
    eval_slot: tuple[int, int] | None = None  # (slot, batch size) of that evaluation, if recorded
    start_key: tuple[int, int] | None = None  # the run's one start state's key (None: each episode's own)


# ---- reading a run directory (read-only) -----------------------------------------------------------


def archive_directory(path: str) -> str:
    """The archive store of a run directory (`RUN_DIR/archive/`), or `path` itself if it holds one."""
    for candidate in (os.path.join(path, "archive"), path):
        if ArchiveStore.exists(candidate):
            return candidate
    raise FileNotFoundError(f"no archive in {path}: looked for {os.path.join(path, 'archive', ArchiveStore.META)} "
                            f"and {os.path.join(path, ArchiveStore.META)}")


def read_archive(path: str, attempts: int = 5) -> tuple[Archive, dict, int]:
    """(archive, info, seq) of the store under `path` (a run dir or an archive dir), without writing.

    `ArchiveStore(directory)` would open the journal for appending and cut a torn tail off it, which must
    not happen while a server is appending; this reads the snapshot and the journal's intact records only.
    If a server snapshots (and empties its journal) between the two reads, the journal's records no longer
    follow the snapshot read; then it reads again.
    """
    directory = archive_directory(path)
    with open(os.path.join(directory, ArchiveStore.META), "rb") as f:
        meta = unpack_trusted(f.read())
    tessellation = Tessellation.from_dict(meta["tessellation"])
    for _ in range(attempts):
        archive = Archive(tessellation, meta["genotype_size"], meta["qd_offset"])
        seq = 0
        snapshot = os.path.join(directory, ArchiveStore.SNAPSHOT)
        if os.path.exists(snapshot):
            with open(snapshot, "rb") as f:
                snap = unpack_trusted(f.read())
            archive.restore(snap["state"])
            seq = int(snap["seq"])
        records, _ = read_records(os.path.join(directory, ArchiveStore.JOURNAL))
        consistent = True
        for payload in records:
            try:
                record = unpack_trusted(payload)
                record_seq = int(record["seq"])
            except Exception:  # noqa: BLE001 - an undecodable record ends the intact journal, as for the store
                break
            if record_seq <= seq:
                continue  # already in the snapshot
            if record_seq != seq + 1:
                consistent = False  # the journal was compacted after the snapshot was read
                break
            archive.apply(record["effect"])
            seq = int(record["seq"])
        if consistent:
            return archive, meta["info"], seq
    raise RuntimeError(f"the archive in {directory} kept changing while it was read ({attempts} attempts); "
                       "try again")


# ---- choosing an elite ----------------------------------------------------------------------------


def _choice(cell, best: bool, near) -> str:
    given = [name for name, on in (("cell", cell is not None), ("best", bool(best)), ("near", near is not None)) if on]
    if len(given) > 1:
        raise ValueError(f"give exactly one of cell, best or near, got {' and '.join(given)}")
    return given[0] if given else "best"


def _check_cell(cell, num_cells: int) -> int:
    if isinstance(cell, (bool, np.bool_)) or not isinstance(cell, (int, np.integer)):
        raise ValueError(f"cell must be an integer, got {cell!r}")
    if not 0 <= int(cell) < num_cells:
        raise ValueError(f"cell {int(cell)} is out of range: the archive has {num_cells} cells (0..{num_cells - 1})")
    return int(cell)


def _check_near(near, descriptor_size: int, task: str) -> np.ndarray:
    target = np.asarray(near, np.float64).reshape(-1)
    if len(target) != descriptor_size:
        raise ValueError(f"near must have {descriptor_size} values (the descriptor size of {task}), "
                         f"got {len(target)}")
    if not np.all(np.isfinite(target)):
        raise ValueError(f"near must be finite numbers, got {target.tolist()}")
    return target.astype(np.float32)


def _is_client(source) -> bool:
    return hasattr(source, "query") and hasattr(source, "info") and not isinstance(source, (str, os.PathLike))


def find_elite(source, cell: int | None = None, best: bool = False, near=None) -> Elite:
    """The elite of `cell`, the fittest (`best`, the default) or the one whose stored descriptor is nearest
    to `near` (Euclidean; the lowest cell on ties, as the service's `Query`).

    `source`: a run directory (or archive directory) path, or an `ArchiveClient`. Raises ValueError for a
    cell out of range or `near` of the wrong size, LookupError for an empty archive or cell.
    """
    how = _choice(cell, best, near)
    if _is_client(source):
        info = source.info()
        where = f"archive service {getattr(source, 'address', '')}".strip()
        num_cells, d = int(info["num_cells"]), int(info["descriptor_size"])
    else:
        archive, info, _ = read_archive(os.fspath(source))
        where = archive_directory(os.fspath(source))
        num_cells, d = archive.tessellation.num_cells, archive.tessellation.descriptor_size
    task = info.get("task", "?")

    if how == "cell":
        cell = _check_cell(cell, num_cells)
    elif how == "near":
        target = _check_near(near, d, task)

    if _is_client(source):
        if how == "cell":
            rows = source.query(cells=[cell], genotypes=True)
        elif how == "near":
            rows = source.query(nearest=target, k=1, genotypes=True)
        else:
            rows = source.query(top=1, genotypes=True)
        num_elites = None
        if not len(rows["cells"]):
            num_elites = int(source.metrics()["num_elites"])
    else:
        filled = archive.filled_cells
        num_elites = len(filled)
        if how == "cell":
            chosen = filled[filled == cell]
        elif how == "near" and num_elites:
            dist = np.linalg.norm(archive.descriptors[filled] - target, axis=1)
            chosen = filled[np.argsort(dist, kind="stable")[:1]]
        else:
            chosen = filled[np.argsort(-archive.fitness[filled], kind="stable")[:1]]
        rows = archive.rows(chosen, genotypes=True)

    if not len(rows["cells"]):
        if num_elites == 0:
            raise LookupError(f"the archive in {where} is empty: no elite to replay")
        raise LookupError(f"cell {cell} is empty ({num_elites} of {num_cells} cells are filled)")
    if "episode_length" not in info or "policy" not in info:
        raise ValueError(f"the archive in {where} does not record its episode length and policy definition")
    key = np.asarray(rows["eval_key"][0]) if "eval_key" in rows else np.full(2, -1)
    slot = np.asarray(rows["eval_slot"][0]) if "eval_slot" in rows else np.full(2, -1)
    return Elite(
        genotype=np.array(rows["genotypes"][0], np.float32), cell=int(rows["cells"][0]), id=int(rows["ids"][0]),
        fitness=float(rows["fitness"][0]), descriptor=np.array(rows["descriptors"][0], np.float32),
        task=str(task), episode_length=int(info["episode_length"]), policy=dict(info["policy"]),
        solver=info.get("solver"), source=where, stochastic=bool(info.get("stochastic", False)),
        eval_key=key.astype(np.uint32) if np.all(key >= 0) else None,
        eval_slot=(int(slot[0]), int(slot[1])) if np.all(slot >= 0) else None,
        start_key=None if info.get("start_key") is None else tuple(int(k) for k in info["start_key"]))


# ---- rolling it out -------------------------------------------------------------------------------


def episode_key(seed: int) -> np.ndarray:
    """The per-policy key (uint32 [2]) a replay with `seed` runs under: `jax.random.PRNGKey(seed)`."""
    import jax

    return np.asarray(jax.random.PRNGKey(int(seed)), np.uint32)


def _config(elite: Elite, run: Episode, episode_length: int | None, stochastic: bool | None):
    """The evaluator config that replays `run` of `elite`: the archive's start for its own evaluation, the
    key's own random start for another episode."""
    from evaluators.rollout import EvaluatorConfig
    from evaluators.tasks import SolverSettings
    from learner.networks import PolicySpec

    spec = PolicySpec.from_dict(elite.policy)
    stochastic = elite.stochastic if stochastic is None else bool(stochastic)
    if stochastic and spec.head != "gaussian":
        raise ValueError(f"stochastic replay samples Gaussian-head actions; this elite's policy head is {spec.head!r}")
    solver = SolverSettings()
    if elite.solver:
        fields = {f.name for f in dataclasses.fields(SolverSettings)}
        solver = SolverSettings(**{k: v for k, v in elite.solver.items() if k in fields})
    return EvaluatorConfig(task=elite.task, episode_length=int(episode_length or elite.episode_length), policy=spec,
                           stochastic=stochastic, solver=solver,
                           start_key=elite.start_key if run.source == "archive" else None)


@functools.lru_cache(maxsize=8)
def _evaluator(config):
    from evaluators.rollout import build_evaluator

    return build_evaluator(config)


@dataclasses.dataclass(frozen=True)
class Episode:
    """Which episode a replay runs: the per-policy key and the slot of the batch it runs in."""

    key: np.ndarray  # [2] uint32
    slot: int
    batch: int
    source: str  # "archive" (the elite's own evaluation), "seed" or "key"


def episode(elite: Elite, seed: int | None = None, key=None) -> Episode:
    """An explicit `key` (uint32 [2]), else `episode_key(seed)`, else the elite's recorded key and slot, else
    `episode_key(0)`; the last three in a batch of one."""
    if key is not None:
        key = np.asarray(key)
        if key.shape != (2,) or not np.issubdtype(key.dtype, np.integer):
            raise ValueError(f"key must be 2 unsigned 32-bit integers (a raw PRNGKey), got {key.dtype} "
                             f"{list(key.shape)}")
        return Episode(key.astype(np.uint32), 0, 1, "key")
    if seed is None and elite.eval_key is not None:
        slot, batch = elite.eval_slot or (0, 1)
        return Episode(elite.eval_key, slot, batch, "archive")
    return Episode(episode_key(0 if seed is None else seed), 0, 1, "seed")


def _in_slot(elite: Elite, run: Episode) -> tuple[np.ndarray, np.ndarray]:
    """The batch of `run.batch` copies of the elite and its key whose `run.slot` is replayed."""
    return (np.repeat(np.asarray(elite.genotype, np.float32)[None], run.batch, axis=0),
            np.repeat(run.key[None], run.batch, axis=0))


def replay(elite: Elite, seed: int | None = None, episode_length: int | None = None, stochastic: bool | None = None,
           key=None) -> dict:
    """Roll the elite out once with the evaluators' own rollout and report.

    By default the elite's own evaluation is replayed (its recorded key, slot and batch size, the archive's
    episode length and action sampling): then `exact` is True and the return and descriptor are the stored
    ones on the kind of device the run evaluated on. `seed` / `key` replay another episode (see `episode`).
    Returns `return` (the episode's fitness, also as `fitness`), `descriptor`, `steps` (steps alive, the one
    it fell at included), `terminated`, `key`, `key_from`, `slot` ([slot, batch size]), `exact`, and the
    elite's `stored_fitness` and `stored_descriptor` for comparison.
    """
    import jax

    run = episode(elite, seed, key)
    config = _config(elite, run, episode_length, stochastic)
    evaluation, transitions = jax.device_get(_evaluator(config)(*_in_slot(elite, run)))
    fitness = float(evaluation.fitness[run.slot])
    exact = (run.source == "archive" and elite.eval_slot is not None and config.episode_length == elite.episode_length
             and config.stochastic == elite.stochastic)
    return {
        "task": elite.task, "cell": elite.cell, "id": elite.id, "seed": seed, "key": run.key.tolist(),
        "key_from": run.source, "slot": [run.slot, run.batch], "exact": exact,
        "episode_length": config.episode_length, "stochastic": config.stochastic,
        "return": fitness, "fitness": fitness, "descriptor": [float(x) for x in evaluation.descriptors[run.slot]],
        "steps": int(np.sum(transitions.valid[run.slot])), "terminated": bool(np.any(transitions.terminations[run.slot])),
        "stored_fitness": float(elite.fitness), "stored_descriptor": [float(x) for x in elite.descriptor],
    }


@functools.lru_cache(maxsize=8)
def _trajectory_fn(config):
    """Jitted, vmapped `(genotypes [N, G], keys [N, 2]) -> (qpos0 [N, nq], qpos [N, T, nq], valid [N, T],
    rewards [N, T])`: the rollout's episodes (same start, same action keys), recording positions instead of
    transitions."""
    import jax
    import jax.numpy as jnp

    from evaluators.rollout import episode_keys

    evaluator = _evaluator(config)
    task, policy, unroll = evaluator.task, evaluator.policy, evaluator.substep_unroll

    start_key = None if config.start_key is None else jnp.asarray(config.start_key, jnp.uint32)

    def one(genotype, key):
        params = policy.unravel(genotype)
        reset_key, action_key = episode_keys(key, start_key)
        data = task.reset(reset_key)

        def env_step(carry, t):
            data, obs, alive = carry
            act_key = jax.random.fold_in(action_key, t) if config.stochastic else None
            data, out = task.step(data, policy.act(params, obs, act_key), unroll)
            return (data, out.obs, alive & ~out.terminated), (data.qpos, alive, jnp.where(alive, out.reward, 0.0))

        _, (qpos, valid, rewards) = jax.lax.scan(env_step, (data, task.observe(data), jnp.ones((), bool)),
                                                 jnp.arange(config.episode_length))
        return data.qpos, qpos, valid, rewards

    return jax.jit(jax.vmap(one))


def trajectory(elite: Elite, seed: int | None = None, episode_length: int | None = None,
               stochastic: bool | None = None, key=None) -> tuple[np.ndarray, float]:
    """The joint positions of the replayed episode (the same one as `replay`, in the same slot),
    [steps + 1, nq] (the start, then after each step alive), and its return."""
    import jax

    run = episode(elite, seed, key)
    config = _config(elite, run, episode_length, stochastic)
    qpos0, qpos, valid, rewards = (x[run.slot] for x in jax.device_get(_trajectory_fn(config)(*_in_slot(elite, run))))
    steps = int(np.sum(valid))
    return np.concatenate([qpos0[None], qpos[:steps]]), float(np.sum(rewards))


def _gl_backend() -> str:
    """MUJOCO_GL if set, else glfw with a DISPLAY, else egl (headless)."""
    return os.environ.get("MUJOCO_GL", "").lower().strip() or ("glfw" if os.environ.get("DISPLAY") else "egl")


def _renderer(model, width: int, height: int):
    """`mujoco.Renderer` on the GL backend `_gl_backend()` names.

    MuJoCo picks its GL backend from MUJOCO_GL once, when it is first imported (long before this: the
    tasks import it), and falls back to GLFW, which needs a display. So the Renderer is given the wanted
    backend's GLContext here instead. MUJOCO_GL itself is not set for the process: a backend whose library
    is missing (OSMesa) makes `import mujoco` itself fail.
    """
    import mujoco
    from mujoco.rendering.classic import gl_context

    backend = _gl_backend()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            GLContext = getattr(gl_context, "GLContext", None)
        loaded = getattr(gl_context, "GLContext", None)
        gl_context.GLContext = GLContext
        try:
            return mujoco.Renderer(model, height=height, width=width)
        finally:
            gl_context.GLContext = loaded
    except Exception as err:  # noqa: BLE001 - every backend fails differently (ImportError, FatalError, ...)
        raise RuntimeError(
            f"rendering needs an OpenGL context (EGL or OSMesa headless, GLFW with a display), and none could be "
            f"created with MUJOCO_GL={backend} ({type(err).__name__}: {err}). Set MUJOCO_GL=egl or osmesa where "
            "one is installed; replaying without a video (the return/descriptor printout) still works.") from err


def render(elite: Elite, path: str, seed: int | None = None, episode_length: int | None = None,
           width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT, fps: float | None = None,
           stochastic: bool | None = None, key=None, camera: str | int | None = "track") -> str:
    """Replay the elite's episode (the same key and slot as `replay`) and write its frames to a GIF at `path`.

    One frame for the start and one per step alive, at `fps` (default: real time, 1 / the task's control
    dt). `camera`: a model camera's name or id (the tasks' models have a tracking camera, "track"), or None
    for MuJoCo's default free camera. Raises RuntimeError when no OpenGL context can be created.
    """
    if not str(path).lower().endswith(".gif"):
        raise ValueError(f"the video is written as a GIF: give a path ending in .gif, got {path!r}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"width and height must be positive, got {width} x {height}")
    import mujoco
    from PIL import Image

    task = _evaluator(_config(elite, episode(elite, seed, key), episode_length, stochastic)).task
    model = task.mj_model
    offscreen = (int(model.vis.global_.offwidth), int(model.vis.global_.offheight))
    if width > offscreen[0] or height > offscreen[1]:
        raise ValueError(f"{width} x {height} exceeds the model's offscreen buffer {offscreen[0]} x {offscreen[1]}")
    if isinstance(camera, str):
        camera = camera if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) >= 0 else None
    qpos, _ = trajectory(elite, seed, episode_length, stochastic, key)
    renderer = _renderer(model, int(width), int(height))
    try:
        data = mujoco.MjData(model)
        frames = []
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            if camera is None:
                renderer.update_scene(data)
            else:
                renderer.update_scene(data, camera=camera)
            frames.append(Image.fromarray(renderer.render()))
    finally:
        renderer.close()
    duration_ms = max(10, int(round(1000.0 / (fps or 1.0 / task.dt))))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=duration_ms, loop=0)
    return str(path)


# ---- the command line (its arguments: services.cli) ------------------------------------------


def _err(message: str) -> None:
    print(f"gacqd replay: {message}", file=sys.stderr, flush=True)


def _vector(values) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in values) + "]"


def command(args: argparse.Namespace) -> int:
    """`gacqd replay`; returns the exit code."""
    if (args.run_dir is None) == (args.address is None):
        _err("give exactly one source: a RUN_DIR or --archive HOST:PORT")
        return 2
    client = None
    try:
        if args.address is not None:
            from services.archive.client import ArchiveClient

            client = ArchiveClient(args.address, token=args.token, tls=args.tls_ca or (True if args.tls else None))
        elite = find_elite(client or args.run_dir, cell=args.cell, best=args.best, near=args.near)
        result = replay(elite, seed=args.seed, episode_length=args.episode_length, stochastic=args.stochastic)
    except (ValueError, LookupError, FileNotFoundError, RuntimeError) as err:
        _err(str(err))
        return 1
    finally:
        if client is not None:
            client.close()

    video_error = None
    if args.video:
        try:
            result["video"] = render(elite, args.video, seed=args.seed, episode_length=args.episode_length,
                                     width=args.width, height=args.height, fps=args.fps, stochastic=args.stochastic)
        except (RuntimeError, ValueError) as err:
            video_error = str(err)
            result["video_error"] = video_error
    if args.json:
        print(json.dumps(result))
    else:
        which = {"archive": f"its own evaluation (slot {result['slot'][0]} of {result['slot'][1]}"
                            f"{', exact' if result['exact'] else ''})",
                 "seed": f"seed {0 if args.seed is None else args.seed} (another episode than the stored one)",
                 }[result["key_from"]]
        print(f"{elite.task}: cell {elite.cell} (elite {elite.id}) from {elite.source}; {which}, "
              f"T={result['episode_length']}{', stochastic' if result['stochastic'] else ''}")
        print(f"  return      {result['return']:10.3f}   stored {result['stored_fitness']:10.3f}")
        print(f"  descriptor  {_vector(result['descriptor'])}   stored {_vector(result['stored_descriptor'])}")
        print(f"  steps alive {result['steps']} of {result['episode_length']}"
              f"{' (fell)' if result['terminated'] else ''}")
        if "video" in result:
            print(f"  video       {result['video']}")
    if video_error:
        _err(video_error)
        return 1
    return 0
