"""Elite playback: one elite of an archive rolled out again, its return and descriptor beside the stored ones.

The elite comes from a run directory (its archive store, read without writing anything, so it is safe
while a server still appends to it: `archive_store.store.read_store`) or from a running archive service
(`ArchiveClient`), chosen with the archive's own queries (the fittest, a cell, the nearest descriptor).

**Exact playback.** An evaluation is a pure function of the genotype, its per-policy key, the run's start key
(the archive's `start_key`: the one start state of every evaluation of the run; none where each evaluation
started from its own key's state) and where it ran: the size of the evaluator's batch and its slot in it (XLA
computes a slot of a vmapped batch the same way every time, but not every slot, nor every batch size, the
same way), on the same kind of device. The coordinator records the key and the slot of every elite
(`eval_key`, `eval_slot`), and `play(elite)` rolls it out again from that start under that key, in that slot
of a batch of that size, with the evaluators' own rollout: the return and descriptor are the stored fitness
and descriptor, bit for bit, on the kind of device the run evaluated on. A `seed` (key
`jax.random.PRNGKey(seed)`) or an explicit `key` instead plays another episode, from the random start state
that key draws, in a batch of one.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import numpy as np

from archive_store.store import ArchiveStore, read_store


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


def archive_directory(path: str) -> str:
    """The archive store of a run directory (`RUN_DIR/archive/`), or `path` itself if it holds one."""
    from services.run.run_dir import RunDirectory

    run = RunDirectory(path)
    if run.has_archive:
        return run.archive
    if ArchiveStore.exists(path):
        return path
    raise FileNotFoundError(f"no archive in {path}: looked for {os.path.join(run.archive, ArchiveStore.META)} "
                            f"and {os.path.join(path, ArchiveStore.META)}")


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
    to `near` (Euclidean; the lowest cell on ties), by the archive's queries.

    `source`: a run directory (or archive directory) path, or an `ArchiveClient`. Raises ValueError for a
    cell out of range or `near` of the wrong size, LookupError for an empty archive or cell.
    """
    how = _choice(cell, best, near)
    if _is_client(source):
        info = source.info()
        where = f"archive service {getattr(source, 'address', '')}".strip()
        num_cells, d = int(info["num_cells"]), int(info["descriptor_size"])
    else:
        where = archive_directory(os.fspath(source))
        archive, info, _ = read_store(where)
        num_cells, d = archive.tessellation.num_cells, archive.tessellation.descriptor_size
    task = info.get("task", "?")
    if how == "cell":
        cell = _check_cell(cell, num_cells)
    elif how == "near":
        target = _check_near(near, d, task)

    if _is_client(source):
        query = {"cell": {"cells": [cell]}, "near": {"nearest": target if how == "near" else None, "k": 1},
                 "best": {"top": 1}}[how]
        rows = source.query(**query, genotypes=True)
        num_elites = int(source.metrics()["num_elites"]) if not len(rows["cells"]) else None
    else:
        chosen = {"cell": lambda: archive.in_cells([cell]), "near": lambda: archive.nearest(target, 1),
                  "best": lambda: archive.top(1)}[how]()
        rows, num_elites = archive.rows(chosen, genotypes=True), archive.num_elites

    if not len(rows["cells"]):
        if num_elites == 0:
            raise LookupError(f"the archive in {where} is empty: no elite to play back")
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
    """The per-policy key (uint32 [2]) a playback with `seed` runs under: `jax.random.PRNGKey(seed)`."""
    import jax

    return np.asarray(jax.random.PRNGKey(int(seed)), np.uint32)


@dataclasses.dataclass(frozen=True)
class Playback:
    """Which episode a playback runs: the per-policy key and the slot of the batch it runs in."""

    key: np.ndarray  # [2] uint32
    slot: int
    batch: int
    source: str  # "archive" (the elite's own evaluation), "seed" or "key"


def which(elite: Elite, seed: int | None = None, key=None) -> Playback:
    """An explicit `key` (uint32 [2]), else `episode_key(seed)`, else the elite's recorded key and slot, else
    `episode_key(0)`; the last three in a batch of one."""
    if key is not None:
        key = np.asarray(key)
        if key.shape != (2,) or not np.issubdtype(key.dtype, np.integer):
            raise ValueError(f"key must be 2 unsigned 32-bit integers (a raw PRNGKey), got {key.dtype} "
                             f"{list(key.shape)}")
        return Playback(key.astype(np.uint32), 0, 1, "key")
    if seed is None and elite.eval_key is not None:
        slot, batch = elite.eval_slot or (0, 1)
        return Playback(elite.eval_key, slot, batch, "archive")
    return Playback(episode_key(0 if seed is None else seed), 0, 1, "seed")


def evaluator_config(elite: Elite, playback: Playback, episode_length: int | None = None,
                     stochastic: bool | None = None, record_qpos: bool = False):
    """The evaluator config that plays `playback` of `elite`: the archive's start for its own evaluation, the
    key's own random start for another episode."""
    from evaluators.evaluation import EvaluatorConfig
    from evaluators.task_specs import SolverSettings
    from learner.config import PolicySpec

    spec = PolicySpec.from_dict(elite.policy)
    stochastic = elite.stochastic if stochastic is None else bool(stochastic)
    if stochastic and spec.head != "gaussian":
        raise ValueError(f"stochastic playback samples Gaussian-head actions; this elite's policy head is "
                         f"{spec.head!r}")
    solver = SolverSettings()
    if elite.solver:
        fields = {f.name for f in dataclasses.fields(SolverSettings)}
        solver = SolverSettings(**{k: v for k, v in elite.solver.items() if k in fields})
    return EvaluatorConfig(task=elite.task, episode_length=int(episode_length or elite.episode_length), policy=spec,
                           stochastic=stochastic, solver=solver,
                           start_key=elite.start_key if playback.source == "archive" else None,
                           record_qpos=record_qpos)


@functools.lru_cache(maxsize=8)
def evaluator(config):
    """The rollout of `config`, built once per process."""
    from evaluators.rollout import build_evaluator

    return build_evaluator(config)


def rollout(elite: Elite, playback: Playback, episode_length: int | None = None, stochastic: bool | None = None,
            record_qpos: bool = False):
    """(config, Evaluation, Transitions) of `playback` in its slot of a batch of `playback.batch` copies of the
    elite."""
    import jax

    config = evaluator_config(elite, playback, episode_length, stochastic, record_qpos)
    genotypes = np.repeat(np.asarray(elite.genotype, np.float32)[None], playback.batch, axis=0)
    keys = np.repeat(playback.key[None], playback.batch, axis=0)
    evaluation, transitions = jax.device_get(evaluator(config)(genotypes, keys))
    slot = playback.slot
    return config, jax.tree.map(lambda x: x[slot], evaluation), jax.tree.map(lambda x: x[slot], transitions)


def play(elite: Elite, seed: int | None = None, episode_length: int | None = None, stochastic: bool | None = None,
         key=None) -> dict:
    """Roll the elite out once with the evaluators' own rollout and report.

    By default the elite's own evaluation is played again (its recorded key, slot and batch size, the archive's
    start, episode length and action sampling): then `exact` is True and the return and descriptor are the
    stored ones on the kind of device the run evaluated on. `seed` / `key` play another episode (see
    `which`). Returns `return` (the episode's fitness, also as `fitness`), `descriptor`, `steps` (steps
    alive, the one it fell at included), `terminated`, `key`, `key_from`, `slot` ([slot, batch size]),
    `exact`, and the elite's `stored_fitness` and `stored_descriptor` for comparison.
    """
    playback = which(elite, seed, key)
    config, evaluation, transitions = rollout(elite, playback, episode_length, stochastic)
    fitness = float(evaluation.fitness)
    exact = (playback.source == "archive" and elite.eval_slot is not None
             and config.episode_length == elite.episode_length and config.stochastic == elite.stochastic)
    return {
        "task": elite.task, "cell": elite.cell, "id": elite.id, "seed": seed, "key": playback.key.tolist(),
        "key_from": playback.source, "slot": [playback.slot, playback.batch], "exact": exact,
        "episode_length": config.episode_length, "stochastic": config.stochastic,
        "return": fitness, "fitness": fitness, "descriptor": [float(x) for x in evaluation.descriptors],
        "steps": int(np.sum(transitions.valid)), "terminated": bool(np.any(transitions.terminations)),
        "stored_fitness": float(elite.fitness), "stored_descriptor": [float(x) for x in elite.descriptor],
    }


def trajectory(elite: Elite, seed: int | None = None, episode_length: int | None = None,
               stochastic: bool | None = None, key=None) -> tuple[np.ndarray, float]:
    """The joint positions of the played episode (the same one as `play`, in the same slot, by the rollout
    compiled with `record_qpos`), [steps + 1, nq] (the start, then after each step alive), and its return."""
    _, evaluation, transitions = rollout(elite, which(elite, seed, key), episode_length, stochastic, record_qpos=True)
    steps = int(np.sum(transitions.valid))
    return transitions.qpos[:steps + 1], float(evaluation.fitness)
