"""The coordinator: the paper's Algorithm "Generalized Actor-Critic QD-RL" over the real services.

One generation (`sync` pipeline, the paper's order; reproducible for a seed):

    select    2 * n_ga + n_pg parents from the archive service (uniform over filled cells)
    vary      GA iso+line on n_ga pairs (here), PG variation of n_pg parents (learner), the greedy actor
    evaluate  all B offspring on the evaluator pool (transitions stay in Ray's object store)
    insert    the whole batch into the archive service in one request (request id RUN:GENERATION), an
              origin per row (init, ga, pg, actor), so each addition counts for the operator that made it
    learn     the pool's transition references to the learner, then train(): G loops of G_critic / G_actor

Generation 0 evaluates B random policies. Single-policy runs (`mode = "single-policy"`) instead train
one actor for T steps of B parallel environments per generation and insert the greedy actor.

The run directory holds `config.toml`, `run.json`, `metrics.jsonl` / `metrics.csv` (one row per
generation), `archive/` (the embedded archive's snapshot and journal), `checkpoints/` and `plots/`.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import time
import uuid
from typing import Any, Callable

import jax
import numpy as np
import ray

from archive_store.archive import ORIGINS, Status
from archive_store.journal import atomic_write
from archive_store.serialization import pack, unpack_trusted
from archive_store.store import RequestIdReused
from learner.replay import Batch, ReplayState
from services.archive.client import ArchiveClient
from services.run.config import RunConfig, load_toml, to_toml

log = logging.getLogger("gacqd.run")

METRICS_COLUMNS = (
    "generation", "evaluations", "time", "qd_score", "coverage", "max_fitness", "mean_fitness", "num_elites",
    "offspring_init", "offspring_ga", "offspring_pg", "offspring_actor",
    "added_init", "added_ga", "added_pg", "added_actor",
    "time_select", "time_vary", "time_train", "time_evaluate", "time_insert", "time_learn", "time_checkpoint",
    "time_generation", "env_steps", "env_steps_per_s", "learner_steps_per_s",
    "critic_loss", "actor_loss", "alpha", "train_return", "replay_size",
    "staleness_p50", "staleness_max", "slot_occupancy", "learner_busy",  # async only
    "learner_steps_lost",
)
CHECKPOINT = "checkpoint.msgpack"
REPLAY_PREFIX = "replay-"  # replay-GENERATION.msgpack
REPLAY_TREE = jax.tree.structure(ReplayState(Batch(*[0] * 5), 0, 0))


START_STREAM = 2**32 - 1  # fold_in stream of a run's start key; generations use streams 0, 1, 2, ...


def start_key(config: RunConfig) -> tuple[int, int] | None:
    """The raw key of the run's one start state (`task.start = "fixed"`), drawn from its seed; None for a
    fresh random start per evaluation."""
    if config.task.start == "random":
        return None
    key = np.asarray(jax.random.fold_in(jax.random.PRNGKey(config.seed), START_STREAM), np.uint32)
    return int(key[0]), int(key[1])


def batch_split(config: RunConfig, with_actor: bool = True) -> dict[str, int]:
    """Offspring per origin for one generation (after the first): the actor takes one of the PG slots
    (`with_actor=False`: a batch made from a learner state whose actor is in an earlier batch already)."""
    b = config.batch_size
    n_ga = int(round((1.0 - config.variation.p_pg) * b))
    n_actor = 1 if config.variation.actor_injection and b - n_ga > 0 and with_actor else 0
    return {"ga": n_ga, "pg": b - n_ga - n_actor, "actor": n_actor}


def placement(cluster_gpus: float, num_workers: int) -> tuple[float, float]:
    """(learner GPUs, GPUs per evaluator worker): share one GPU half and half; with several GPUs the
    learner takes GPU 0 and the workers share the others (whole GPUs each where there are enough)."""
    if cluster_gpus <= 0:
        return 0.0, 0.0
    if cluster_gpus < 2:
        return cluster_gpus / 2, cluster_gpus / 2 / num_workers
    per_worker = (cluster_gpus - 1) / num_workers
    return 1.0, float(math.floor(per_worker)) if per_worker >= 1 else per_worker


def ga_iso_line(x: np.ndarray, y: np.ndarray, iso_sigma: float, line_sigma: float,
                rng: np.random.Generator) -> np.ndarray:
    """Iso+line variation (Vassiliades & Mouret 2018): x + iso_sigma * N(0, I) + line_sigma * N(0, 1) * (y - x)."""
    iso = rng.standard_normal(x.shape, np.float32) * iso_sigma
    line = rng.standard_normal((len(x), 1), np.float32) * line_sigma
    return (x + iso + line * (y - x)).astype(np.float32)


class Offspring:
    """One batch of offspring by origin, parts of it still being made on the learner (Ray object refs)."""

    def __init__(self, groups: dict[str, Any], parent_ids: dict[str, np.ndarray]):
        self.groups, self.parent_ids = groups, parent_ids

    @property
    def pending(self) -> list[ray.ObjectRef]:
        return [v for v in self.groups.values() if isinstance(v, ray.ObjectRef)]

    def wait(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """(genotypes by origin, [n, 2] parent ids by origin), in the batch's order: ga, pg, actor."""
        for origin, value in self.groups.items():
            if isinstance(value, ray.ObjectRef):
                genotypes = ray.get(value)
                self.groups[origin] = genotypes[None] if origin == "actor" else genotypes
        return self.groups, self.parent_ids


class RunDirectory:
    """The files of one run; metrics rows are appended as each generation ends."""

    def __init__(self, path: str):
        self.path = os.path.abspath(path)
        self.checkpoints = os.path.join(self.path, "checkpoints")
        self.plots = os.path.join(self.path, "plots")
        self.archive = os.path.join(self.path, "archive")
        self.metrics_jsonl = os.path.join(self.path, "metrics.jsonl")
        self.metrics_csv = os.path.join(self.path, "metrics.csv")

    def create(self, config: RunConfig) -> dict:
        if os.path.exists(os.path.join(self.path, "config.toml")):
            raise FileExistsError(f"{self.path} already holds a run: resume it with `gacqd resume {self.path}` "
                                  "or choose another --run-dir")
        for d in (self.path, self.checkpoints, self.plots):
            os.makedirs(d, exist_ok=True)
        atomic_write(os.path.join(self.path, "config.toml"), to_toml(config).encode())
        info = {"run_id": uuid.uuid4().hex, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "preset": config.preset, "task": config.task.name}
        atomic_write(os.path.join(self.path, "run.json"), json.dumps(info, indent=2).encode())
        self.write_rows([])
        return info

    def open(self) -> tuple[RunConfig, dict]:
        config_path = os.path.join(self.path, "config.toml")
        if not os.path.exists(config_path):
            raise FileNotFoundError(f"{self.path} is not a run directory (no config.toml)")
        with open(os.path.join(self.path, "run.json")) as f:
            return load_toml(config_path), json.load(f)

    def rows(self) -> list[dict]:
        if not os.path.exists(self.metrics_jsonl):
            return []
        with open(self.metrics_jsonl) as f:
            return [json.loads(line) for line in f if line.strip()]

    def write_rows(self, rows: list[dict]) -> None:
        """Rewrite both metrics files with exactly `rows` (used on create and on resume)."""
        atomic_write(self.metrics_jsonl, "".join(json.dumps(r) + "\n" for r in rows).encode())
        with open(self.metrics_csv + ".tmp", "w", newline="") as f:
            writer = csv.DictWriter(f, METRICS_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
        os.replace(self.metrics_csv + ".tmp", self.metrics_csv)

    def append_row(self, row: dict) -> None:
        with open(self.metrics_jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
        with open(self.metrics_csv, "a", newline="") as f:
            csv.DictWriter(f, METRICS_COLUMNS, extrasaction="ignore").writerow(row)

    def save_checkpoint(self, checkpoint: dict, replay: Any | None) -> None:
        """The checkpoint, and with it (every `replay_every`) the replay buffer in a file of its generation.
        The replay file is written first and the older ones removed only once the checkpoint is: a run killed
        in between leaves a replay newer than its checkpoint, which `load_checkpoint` passes over."""
        if replay is not None:
            atomic_write(self._replay_path(checkpoint["generation"]),
                         pack({"generation": checkpoint["generation"], "leaves": jax.tree.leaves(replay)}))
        atomic_write(os.path.join(self.checkpoints, CHECKPOINT), pack(checkpoint))
        kept = self._replay_generation(checkpoint["generation"])
        for generation in self._replay_generations():
            if generation != kept:
                os.remove(self._replay_path(generation))

    def load_checkpoint(self) -> tuple[dict | None, dict | None]:
        """The last checkpoint and the newest replay buffer saved at or before it (None for either missing)."""
        def read(path):
            with open(path, "rb") as f:
                return unpack_trusted(f.read())
        path = os.path.join(self.checkpoints, CHECKPOINT)
        if not os.path.exists(path):
            return None, None
        checkpoint = read(path)
        generation = self._replay_generation(checkpoint["generation"])
        return checkpoint, None if generation is None else read(self._replay_path(generation))

    def _replay_path(self, generation: int) -> str:
        return os.path.join(self.checkpoints, f"{REPLAY_PREFIX}{generation}.msgpack")

    def _replay_generations(self) -> list[int]:
        names = (n for n in os.listdir(self.checkpoints) if n.startswith(REPLAY_PREFIX) and n.endswith(".msgpack"))
        return sorted(int(n[len(REPLAY_PREFIX):-len(".msgpack")]) for n in names)

    def _replay_generation(self, at: int) -> int | None:
        return max((g for g in self._replay_generations() if g <= at), default=None)


class Coordinator:
    """Runs generations over connected services: an archive client, an evaluator pool, a learner actor."""

    def __init__(self, config: RunConfig, run: RunDirectory, run_info: dict, archive: ArchiveClient, pool,
                 learner=None, trainer=None, on_generation: Callable[[dict], None] | None = None):
        self.config, self.run, self.run_id = config, run, run_info["run_id"]
        self.archive, self.pool, self.learner, self.trainer = archive, pool, learner, trainer
        self.on_generation = on_generation or (lambda row: None)
        self.generation = 0  # generations completed
        self.last_row: dict | None = None  # the metrics row of generation `generation - 1`
        self.evaluations = 0
        self.elapsed = 0.0  # wall-clock seconds over every session of the run
        self._base_key = jax.random.PRNGKey(config.seed)
        self._network = pool.evaluator.policy

    # ---- randomness: a pure function of (seed, generation), so a resumed run needs no RNG state ----

    def keys(self, generation: int) -> tuple[jax.Array, jax.Array, jax.Array]:
        return tuple(jax.random.split(jax.random.fold_in(self._base_key, generation), 3))

    def _rng(self, generation: int) -> np.random.Generator:
        return np.random.default_rng([self.config.seed, generation])

    # ---- one generation ----------------------------------------------------------------------------

    def step(self) -> dict:
        """Run one generation; returns its metrics row."""
        g = self.generation
        times: dict[str, float] = {}
        clock = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            times[f"time_{name}"] = now - clock
            clock = now

        start = clock
        if self.config.mode == "single-policy":
            row = self._single_policy_generation(g, lap)
        else:
            row = self._qd_generation(g, lap)
        self.generation += 1
        self.evaluations += self.config.batch_size
        metrics = self.archive.metrics()
        self.elapsed += time.perf_counter() - start
        env_seconds = times["time_train" if self.config.mode == "single-policy" else "time_evaluate"]
        row["env_steps_per_s"] = row["env_steps"] / env_seconds if env_seconds > 0 else None
        row.update({"generation": g, "evaluations": self.evaluations,
                    **{k: metrics[k] for k in ("qd_score", "coverage", "max_fitness", "mean_fitness", "num_elites")},
                    **times})
        row.update(time_checkpoint=0.0, time_generation=time.perf_counter() - start, time=self.elapsed)
        self.last_row = row  # a checkpoint carries it: a run stopped before its row is written keeps it
        if self.generation % self.config.checkpoint.every == 0:
            self.checkpoint()
            lap("checkpoint")
            row["time_checkpoint"] = times["time_checkpoint"]
            row["time_generation"] = time.perf_counter() - start
            self.elapsed += row["time_checkpoint"]
            row["time"] = self.elapsed
        self.run.append_row(row)
        self.on_generation(row)
        return row

    def _qd_generation(self, g: int, lap: Callable[[str], None]) -> dict:
        lost = 0
        try:
            groups, parent_ids = self.make_offspring(g, lap).wait()
        except ray.exceptions.RayActorError as err:  # the learner was lost while it made them
            lost += self.learner_lost(err)
            groups, parent_ids = self.make_offspring(g).wait()  # the same parents: the archive has not changed
        lap("vary")
        genotypes = np.concatenate(list(groups.values())).astype(np.float32)
        result = self.pool.evaluate(genotypes, self.keys(g)[2])
        lap("evaluate")
        row = self.insert_batch(g, genotypes, groups, parent_ids, result.evaluation, result.keys, result.slots)
        lap("insert")
        row["env_steps"] = int(np.sum(result.evaluation.episode_lengths))
        if self.learner is not None:
            try:
                metrics = self._learn(result.transitions)
            except ray.exceptions.RayActorError as err:
                lost += self.learner_lost(err)
                metrics = self._learn(result.transitions)  # the transitions are still in the object store
            row.update(self.learner_row(metrics))
            row["learner_steps_lost"] = lost
        lap("learn")
        return row

    def _learn(self, transitions: list[ray.ObjectRef]) -> dict:
        added = self.learner.add.remote(transitions)  # straight from the object store
        return ray.get([added, self.learner.train.remote()])[1]

    def make_offspring(self, index: int, lap: Callable[[str], None] = lambda phase: None,
                       with_actor: bool = True) -> Offspring:
        """Batch `index`'s B offspring, from the archive and learner as they are now: B random policies for
        batch 0; else parents selected (uniform over filled cells), GA iso+line here, and, without waiting,
        PG variation and the greedy actor on the learner (its calls run after those sent before them)."""
        c = self.config
        k_init, k_vary, _ = self.keys(index)
        if index == 0:
            lap("select")
            return Offspring({"init": np.asarray(self._network.init_genotypes(k_init, c.batch_size))},
                             {"init": np.full((c.batch_size, 2), -1, np.int64)})
        split = batch_split(c, with_actor)
        n_ga, n_pg = split["ga"], split["pg"]
        n_parents = 2 * n_ga + n_pg
        rng = self._rng(index)
        selected = self.archive.select(n_parents, seed=int(rng.integers(2**62))) if n_parents else None
        lap("select")
        groups, parent_ids = {}, {}
        if n_ga:
            x, y = selected["genotypes"][:n_ga], selected["genotypes"][n_ga:2 * n_ga]
            groups["ga"] = ga_iso_line(x, y, c.variation.iso_sigma, c.variation.line_sigma, rng)
            parent_ids["ga"] = np.stack([selected["ids"][:n_ga], selected["ids"][n_ga:2 * n_ga]], axis=1)
        if n_pg:
            groups["pg"] = self.learner.vary.remote(selected["genotypes"][2 * n_ga:], np.asarray(k_vary))
            parent_ids["pg"] = np.stack([selected["ids"][2 * n_ga:], np.full(n_pg, -1)], axis=1)
        if split["actor"]:
            groups["actor"] = self.learner.actor.remote()
            parent_ids["actor"] = np.full((1, 2), -1, np.int64)
        return Offspring(groups, parent_ids)

    def insert_batch(self, g: int, genotypes: np.ndarray, groups: dict, parent_ids: dict, ev, keys: np.ndarray,
                slots: np.ndarray | None) -> dict:
        """The generation's one insert (as QDax adds a whole batch at once): offspring of several operators
        competing for a cell are decided together, and each addition counts for its own origin. `ev` has the
        batch's fitness and descriptors, `keys` its evaluation keys and `slots` its (slot, batch size), where a
        replay can repeat them bit for bit (None for streamed episodes)."""
        origins = np.concatenate([np.full(len(v), ORIGINS.index(o), np.uint8) for o, v in groups.items()])
        metadata = {"generation": g, "parents": np.concatenate(list(parent_ids.values())), "eval_key": keys}
        if slots is not None:
            metadata["eval_slot"] = slots
        row = {f"offspring_{origin}": int(np.sum(origins == ORIGINS.index(origin))) for origin in groups}
        request_id = f"{self.run_id}:{g}"
        try:
            reply = self.archive.insert(genotypes, ev.fitness, ev.descriptors, origins, request_id=request_id,
                                        metadata=metadata)
        except RequestIdReused:
            # Resumed after this generation's insert had landed: its re-run selected from an archive that
            # already held it, so its offspring differ. The archive keeps the first batch (one per generation).
            log.warning("generation %d had reached the archive before the interruption (request %s): its re-run's "
                        "offspring are not inserted again, and its additions are not counted", g, request_id)
            return row
        added = reply["status"] <= Status.IMPROVED
        for origin in groups:
            row[f"added_{origin}"] = int(np.sum(added & (origins == ORIGINS.index(origin))))
        return row

    @staticmethod
    def learner_row(metrics: dict) -> dict:
        row = {k: metrics[k] for k in ("critic_loss", "actor_loss", "alpha", "replay_size") if k in metrics}
        if metrics.get("train_seconds"):
            row["learner_steps_per_s"] = metrics["critic_steps"] / metrics["train_seconds"]
        return row

    def _single_policy_generation(self, g: int, lap: Callable[[str], None]) -> dict:
        _, _, k_eval = self.keys(g)
        trained = ray.get(self.trainer.train.remote())
        actor = ray.get(self.trainer.actor.remote())[None]
        lap("train")
        result = self.pool.evaluate(actor, k_eval)  # the greedy actor, measured (not counted as evaluations)
        lap("evaluate")
        row = self.insert_batch(g, actor, {"actor": actor}, {"actor": np.full((1, 2), -1, np.int64)}, result.evaluation,
                           result.keys, result.slots)
        lap("insert")
        row.update(self.learner_row(trained))
        row["train_return"] = trained["mean_return"]
        row["env_steps"] = trained["env_steps"]
        return row

    # ---- before the first generation ---------------------------------------------------------------

    def compile(self) -> dict[str, float]:
        """Compile what a generation runs (or load it from the persistent cache) before the first one: the
        rollout on every worker and, concurrently, the learner's (or trainer's) updates. Seconds per part."""
        if self.config.mode == "single-policy":
            trainer = self.trainer.compile.remote()
            return {"rollout": max(self.pool.warmup(1)), "trainer": ray.get(trainer)}
        parents = [batch_split(self.config)["pg"]]
        if self.config.pipeline == "async":  # and the batches without the actor (see services.run.async_pipeline)
            parents.append(batch_split(self.config, with_actor=False)["pg"])
        learner = self.learner.compile.remote(*parents) if self.learner else None
        if self.config.pipeline == "async":
            seconds = {"rollout": self.pool.compile()}
        else:
            seconds = {"rollout": max(self.pool.warmup(self.config.batch_size))}
        if learner is not None:
            seconds["learner"] = ray.get(learner)
        return seconds

    # ---- checkpoints -------------------------------------------------------------------------------

    def checkpoint(self) -> None:
        """Counters and the learner's networks and optimizers (+ the replay buffer every `replay_every`)."""
        self.write_checkpoint(*self.start_checkpoint())

    def start_checkpoint(self) -> tuple[dict, ray.ObjectRef | None]:
        """A checkpoint of now, the learner's part still on its way: the counters and an object ref to the
        learner's `state()` (it runs after the learner calls sent before it). `write_checkpoint` saves it."""
        checkpoint = {"generation": self.generation, "evaluations": self.evaluations, "elapsed": self.elapsed,
                      "run_id": self.run_id, "time": time.time(), "row": self.last_row}
        service = self.learner or self.trainer
        if service is None:
            return checkpoint, None
        c = self.config.checkpoint
        with_replay = c.replay_every > 0 and self.generation % c.replay_every == 0
        return checkpoint, service.state.remote(include_replay=with_replay)

    def write_checkpoint(self, checkpoint: dict, learner_state: ray.ObjectRef | None) -> None:
        replay = None
        if learner_state is not None:
            saved = ray.get(learner_state)
            checkpoint["learner"] = {**saved, "state": jax.tree.leaves(saved["state"]._replace(replay=None))}
            replay = saved["state"].replay  # None unless with_replay: it has a file of its own
        if checkpoint["generation"] % self.config.checkpoint.archive_snapshot_every == 0:
            self.archive.snapshot()
        self.run.save_checkpoint(checkpoint, replay)

    def restore(self) -> int:
        """Continue from the last checkpoint (if any); returns the generation it resumes at. The metrics files
        are made to agree with it: rows past it are dropped (those generations run again), and the row of its
        last generation, if the run stopped before writing it, is written from the checkpoint's copy."""
        checkpoint, replay = self.run.load_checkpoint()
        rows = [r for r in self.run.rows() if checkpoint and r["generation"] < checkpoint["generation"]]
        if checkpoint and checkpoint.get("row") and (not rows or rows[-1]["generation"] < checkpoint["generation"] - 1):
            rows.append(checkpoint["row"])
        self.run.write_rows(rows)
        if checkpoint is None:
            return 0
        self.generation, self.evaluations = checkpoint["generation"], checkpoint["evaluations"]
        self.elapsed = checkpoint["elapsed"]
        self.last_row = rows[-1] if rows else None
        self._restore_learner(checkpoint, replay)
        return self.generation

    def _restore_learner(self, checkpoint: dict, replay: dict | None) -> None:
        service = self.learner or self.trainer
        if service is not None and "learner" in checkpoint:
            template = ray.get(service.state.remote(include_replay=False))
            treedef = jax.tree.structure(template["state"])
            leaves = checkpoint["learner"]["state"]
            if treedef.num_leaves != len(leaves):
                raise ValueError(f"the checkpoint's learner state has {len(leaves)} arrays, this config's "
                                 f"{treedef.num_leaves}: the config changed since the checkpoint")
            state = jax.tree.unflatten(treedef, leaves)
            if replay is not None:
                state = state._replace(replay=jax.tree.unflatten(REPLAY_TREE, replay["leaves"]))
                log.info("replay buffer restored from generation %d", replay["generation"])
            ray.get(service.restore.remote({**checkpoint["learner"], "state": state}))

    def learner_lost(self, err: Exception) -> int:
        """The learner's process or node was lost (`err`): Ray restarts the actor fresh, and it is given the
        last checkpoint's state. Returns the critic steps lost (those trained since that checkpoint)."""
        service, deadline = self.learner or self.trainer, time.monotonic() + 300
        while True:  # calls fail while Ray restarts the actor
            try:
                ray.get(service.where.remote())
                break
            except ray.exceptions.RayActorError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        checkpoint, replay = self.run.load_checkpoint()
        if checkpoint is not None and "learner" in checkpoint:
            at = checkpoint["generation"]
            self._restore_learner(checkpoint, replay)
        else:
            at = 0  # no checkpoint yet: the restarted learner starts afresh
        c = self.config.learner
        lost = (self.generation - at) * c.num_loops * c.critic_steps
        kept = f"the replay buffer of generation {replay['generation']}" if replay else "an empty replay buffer"
        log.warning("the learner was lost at generation %d (%s); Ray restarted it and it continues from the checkpoint "
                    "of generation %d with %s: %d critic steps lost", self.generation, type(err).__name__, at, kept,
                    lost)
        return lost

    # ---- the loop ----------------------------------------------------------------------------------

    def done(self) -> str | None:
        """Why the run stops now (a budget reached), or None."""
        b = self.config.budget
        if b.generations and self.generation >= b.generations:
            return f"{b.generations} generations"
        if b.evaluations and self.evaluations >= b.evaluations:
            return f"{b.evaluations} evaluations"
        if self.elapsed >= b.seconds:
            return f"time limit {b.time_limit}"
        return None

    def loop(self) -> str:
        """Run to the budget; returns what stopped it."""
        if self.config.pipeline == "async":
            from services.run.async_pipeline import AsyncPipeline

            return AsyncPipeline(self).run()
        while (reason := self.done()) is None:
            self.step()
        if self.generation % self.config.checkpoint.every:
            self.checkpoint()
        return reason


def eta_seconds(config: RunConfig, row: dict, seconds_per_generation: float) -> float | None:
    """Seconds until the first budget limit at `seconds_per_generation` (the recent pace)."""
    b = config.budget
    left = []
    if b.generations:
        left.append((b.generations - row["generation"] - 1) * seconds_per_generation)
    if b.evaluations:
        left.append(-(-(b.evaluations - row["evaluations"]) // config.batch_size) * seconds_per_generation)
    if math.isfinite(b.seconds):
        left.append(b.seconds - row["time"])
    return max(0.0, min(left)) if left else None

