"""What the sync loop does with a batch of offspring: make it (select, vary) and insert it with its origins.

    make      batch 0: B random policies; after it, 2 n_ga + n_pg parents selected from the archive (uniform
              over filled cells, at the generation's `selection_uniforms`), then the emitters
              (`learner.emitters`): GA iso+line here (JAX, on the driver's CPU), PG variation of n_pg parents
              and the greedy actor on the learner (its calls run after those sent before them); all GA until
              the learner's replay holds a training batch (`RunState.replay_ready`). The one-program
              generation (`evaluators.generation`) makes the same batch from the same keys
    insert    the whole batch in one request (request id RUN:GENERATION), an origin per row (init, ga, pg,
              actor), so each addition counts for the operator that made it
"""

from __future__ import annotations

import logging
import time
from typing import Any

import jax
import numpy as np
import ray

from archive_store.archive import ORIGINS, Status
from archive_store.store import RequestIdReused
from learner import emitters
from learner.emitters import Split
from learner.networks import PolicyNetwork
from learner.runtime import transfers
from services.common.config import RunConfig
from services.run import metrics as M
from services.run.state import RunState

log = logging.getLogger("gacqd.run")


def batch_split(config: RunConfig) -> Split:
    """The emitters' split of one of `config`'s generations (after the first): `learner.emitters.batch_split`."""
    v = config.variation
    return emitters.batch_split(config.batch_size, v.p_pg, v.actor_injection)


_iso_line = jax.jit(emitters.iso_line)  # the GA emitter, on the driver's CPU
_uniforms = jax.jit(emitters.selection_uniforms, static_argnums=1)


class Offspring:
    """One batch of offspring by origin, parts of it still being made on the learner (Ray object refs)."""

    def __init__(self, groups: dict[str, Any], parent_ids: dict[str, np.ndarray]):
        self.groups, self.parent_ids = groups, parent_ids

    def wait(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """(genotypes by origin, [n, 2] parent ids by origin), in the batch's order: ga, pg, actor."""
        for origin, value in self.groups.items():
            if isinstance(value, ray.ObjectRef):
                genotypes = ray.get(value)
                transfers.count(transfers.FROM_PROCESS, genotypes)
                self.groups[origin] = genotypes[None] if origin == "actor" else genotypes
        return self.groups, self.parent_ids


def compile_random_policies(state: RunState, policy: PolicyNetwork) -> float:
    """Compile the driver's programs of a first generation (its keys, the random policies) by running them
    once, while the actors start (a resumed run has none to run); returns the seconds taken."""
    start = time.perf_counter()
    if state.generation == 0:
        jax.block_until_ready(policy.init_genotypes(state.keys(0).ga, state.config.batch_size))
    return time.perf_counter() - start


def make_offspring(state: RunState, policy: PolicyNetwork, learner, index: int) -> Offspring:
    """Batch `index`'s B offspring, from the archive and learner as they are now (see the module docstring)."""
    c = state.config
    keys = state.keys(index)
    if index == 0:
        return Offspring({"init": np.asarray(policy.init_genotypes(keys.ga, c.batch_size))},
                         {"init": np.full((c.batch_size, 2), -1, np.int64)})
    # before the learner's replay holds a training batch (a fresh run's first generations, a resumed run or a
    # restarted learner without a replay checkpoint), PG variation would follow critics of zero rows
    split = batch_split(c) if learner is None or state.replay_ready else emitters.ga_only(c.batch_size)
    n_ga, n_pg = split.ga, split.pg
    uniforms = transfers.to_host(_uniforms(keys.select, split.parents)) if split.parents else None
    selected = state.archive.select(split.parents, uniforms=uniforms) if split.parents else None
    groups, parent_ids = {}, {}
    if n_ga:
        x, y = selected["genotypes"][:n_ga], selected["genotypes"][n_ga:2 * n_ga]
        x, y = transfers.to_device((x, y))
        groups["ga"] = transfers.to_host(_iso_line(keys.ga, x, y, c.variation.iso_sigma, c.variation.line_sigma))
        parent_ids["ga"] = np.stack([selected["ids"][:n_ga], selected["ids"][n_ga:2 * n_ga]], axis=1)
    if n_pg:
        groups["pg"] = learner.vary.remote(selected["genotypes"][2 * n_ga:], np.asarray(keys.pg))
        parent_ids["pg"] = np.stack([selected["ids"][2 * n_ga:], np.full(n_pg, -1)], axis=1)
    if split.actor:
        groups["actor"] = learner.actor.remote()
        parent_ids["actor"] = np.full((1, 2), -1, np.int64)
    return Offspring(groups, parent_ids)


def insert_offspring(state: RunState, g: int, groups: dict, parent_ids: dict, evaluation, keys: np.ndarray,
                     slots: np.ndarray | None) -> tuple[dict, dict | None]:
    """Generation `g`'s one insert (as QDax adds a whole batch at once): offspring of several operators
    competing for a cell are decided together, and each addition counts for its own origin. `evaluation` has
    the batch's fitness and descriptors (in the order of `groups`), `keys` its evaluation keys and `slots` its
    (slot, batch size), where a playback can repeat them bit for bit (None for streamed episodes). Returns
    the row's offspring and additions per origin, and the archive's metrics just after the insert (those of
    its first time, for a generation run again after a stop; None where the archive refused it)."""
    genotypes = np.concatenate(list(groups.values())).astype(np.float32)
    origins = np.concatenate([np.full(len(v), ORIGINS.index(o), np.uint8) for o, v in groups.items()])
    metadata = {"generation": g, "parents": np.concatenate(list(parent_ids.values())), "eval_key": keys}
    if slots is not None:
        metadata["eval_slot"] = slots
    columns = {M.offspring(origin): int(np.sum(origins == ORIGINS.index(origin))) for origin in groups}
    request_id = f"{state.run_id}:{g}"
    try:
        reply = state.archive.insert(genotypes, evaluation.fitness, evaluation.descriptors, origins,
                                     request_id=request_id, metadata=metadata)
    except RequestIdReused:
        # A generation run again after a stop is its journaled batch, evaluated again: the archive holds it already
        # and answers it as before. Another batch under its id means the evaluation was not repeatable here.
        log.warning("generation %d was run again after a stop and its batch differs from the one the archive holds "
                    "(request %s): the archive keeps the first, and the re-run's additions are not counted", g,
                    request_id)
        return columns, None
    new = reply["status"] <= Status.IMPROVED
    for origin in groups:
        columns[M.added(origin)] = int(np.sum(new & (origins == ORIGINS.index(origin))))
    return columns, reply["archive"]
