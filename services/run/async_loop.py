"""The `async` pipeline: streaming evaluators, a learner that trains beside them, offspring made ahead.

The GAC loop with the services working at the same time instead of in turn:

    make      a batch of B offspring while fewer batches are in flight (made, not yet inserted) than the archive
              allows (below): parents selected from the archive as it is, GA here, PG variation and the greedy
              actor queued on the learner (so they use its parameters after every train() sent before); one
              actor per learner state, so a batch made before the next train() has one more PG offspring
    evaluate  every worker advances its N slots `chunks_per_poll` chunks per call (evaluators.stream_pool);
              a finished or fallen episode's slot takes the next queued genotype; the next call is sent
              before this loop does its own bookkeeping, so the workers do not wait for it
    insert    each batch, once all its B evaluations have finished and in the order the batches were made, is
              one insert, request id RUN:GENERATION as in `sync`: a batch is this pipeline's generation
    learn     transitions go to the learner as the workers return them (object refs, ahead of the train
              calls); each block queues one train() of G loops, so G keeps its meaning: G loops per B
              evaluations. No new offspring are made while more than one block's train() is still to run,
              so evaluations cannot run ahead of training (where the learner is slower, it sets the pace)

Staleness, per offspring, in generations: the block it was inserted in minus the blocks the archive held when
its parents were selected (`archive`), and minus the train() calls the learner had run when it made it
(`learner`, PG offspring and the actor). Both are 0 in `sync`. Each metrics row has their counts.

Fresh offspring: the batches in flight are at most 1 + min(floor(r x E / B), ceil(slots / B)), E the archive's
elites when a batch is made and r = `evaluation.in_flight_per_elite`: the offspring in flight beyond one batch
never outnumber r x E (a small archive, which each block changes most, is selected from fresh; a full one
feeds every slot). Batches are inserted in the order they were made, so a batch is inserted at most that
bound minus one blocks after its parents were selected: its archive staleness is at most
min(floor(r x E / B), ceil(slots / B)).

Resume is as in `sync`: a checkpoint holds the counters of a block, the number of batches made (a resumed run
makes its next batches under new keys) and the learner state after that block's train(); episodes queued or
running at a stop are dropped (they were not counted), and a block that had reached the archive after the
last checkpoint is refused by its request id when it is run again. Checkpoints are written by a thread of
their own once the learner's part is ready, every `checkpoint.every` blocks or `checkpoint.every_seconds`.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import math
import time
from typing import NamedTuple

import numpy as np
import ray

from archive_store.archive import ORIGINS
from evaluators.evaluation import Evaluation, policy_keys
from services.run import metrics as M
from services.run.offspring import Offspring, batch_split, compile_random_policies, insert_offspring, make_offspring
from services.run.state import RunState

log = logging.getLogger("gacqd.run")


class InFlight(NamedTuple):
    """An offspring in the streaming pool, with what is needed to insert it and to know how stale it was."""

    genotype: np.ndarray  # [G] float32
    origin: str
    parents: np.ndarray  # [2] int64
    key: np.ndarray  # [2] uint32
    archive_generation: int  # blocks in the archive when its parents were selected
    learner_version: int  # train() calls before it was made (the learner state it saw)
    batch: int  # the batch it was made in (batches are inserted whole, in the order they were made)


class Making(NamedTuple):
    offspring: Offspring
    keys: np.ndarray  # [B, 2] uint32
    archive_generation: int
    learner_version: int
    batch: int


class AsyncLoop:
    """Runs a run's generations as blocks of B streamed evaluations (see the module docstring), over a
    streaming pool, the archive service and a learner (None for MAP-Elites)."""


    def __init__(self, state: RunState, pool, learner=None):
        self.state, self.pool, self.learner = state, pool, learner
        self.config, self.policy = state.config, pool.policy
        self.batch_size = self.config.batch_size
        self.chunks = self.config.evaluation.chunks_per_poll
        self.episodes: dict[int, InFlight] = {}  # in the pool, by episode id
        # the evaluations of each batch handed to the pool, in the order they were made: inserted once all in
        self.finished: dict[int, list[tuple[InFlight, float, np.ndarray, int]]] = {}
        self.making: list[Making] = []
        self.next_id = 0
        g = state.generation  # a resumed run's (the loop is made once the state is restored)
        # batch 0 (random policies) only for a fresh run; a resumed one goes on with the batch numbers (their
        # keys) after those made before its checkpoint, so no evaluation already inserted is made again
        self.batches_made = state.loop_state.get("batches_made", g)
        state.checkpoint_extra = lambda: {"batches_made": self.batches_made}
        self.trains_sent = g  # one per block; the learner's state saw this many
        self.actor_version = g - 1  # the learner state whose actor was injected last
        self.trains: list[ray.ObjectRef] = []  # train() calls not yet seen to finish
        self.adds: list[ray.ObjectRef] = []
        self.pending_checkpoint: tuple[dict, ray.ObjectRef | None] | None = None
        # checkpoints are written by a thread of their own, in the order they were taken
        self.writer = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="checkpoint")
        self.writes: list[concurrent.futures.Future] = []
        self.learner_metrics: dict = {}
        self.learner_seconds = 0.0  # train() seconds finished since the last block
        self.learner_steps_lost = 0  # critic steps lost with a lost learner since the last block
        self.slot_steps = 0  # slot x steps advanced since the last block (busy or not)
        self.times: collections.Counter[str] = collections.Counter()
        self.session_start = self.block_start = time.perf_counter()
        self.elapsed_at_start = state.elapsed

    @staticmethod
    def describe(config) -> str:
        """What `compile` compiles."""
        t, e = config.task, config.evaluation
        return f"the {t.name} streaming chunk ({e.slots} slots x {e.chunk_steps} steps, episodes of {t.episode_length})"

    def compile(self) -> dict[str, float]:
        """The streaming chunk on every worker and, concurrently, the learner's train() and vary() of both
        batch shapes (with and without the greedy actor's slot)."""
        splits = (batch_split(self.config).pg, batch_split(self.config, with_actor=False).pg)
        learner = self.learner.compile.remote(*splits) if self.learner else None
        seconds = {"driver": compile_random_policies(self.state, self.policy), "rollout": self.pool.compile()}
        if learner is not None:
            seconds["learner"] = ray.get(learner)
        return seconds

    # ---- budget -----------------------------------------------------------------------------------

    def _may_make(self) -> int:
        """Offspring the budget still allows to be made (beyond those made already)."""
        b, B = self.config.budget, self.batch_size
        if self.elapsed_at_start + time.perf_counter() - self.session_start >= b.seconds:
            return 0
        caps = [math.ceil(b.evaluations / B) * B] if b.evaluations else []
        caps += [b.generations * B] if b.generations else []
        if not caps:
            return B  # time limit only
        in_flight = B * (len(self.finished) + len(self.making))  # a batch is in `finished` from its submission
        return min(caps) - self.state.evaluations - in_flight

    def batches_allowed(self) -> int:
        """Batches that may be in flight now: 1 + min(floor(r x E / B), ceil(slots / B)) (module docstring)."""
        row = self.state.last_row or {}
        lag = math.floor(self.config.evaluation.in_flight_per_elite * row.get(M.NUM_ELITES, 0) / self.batch_size)
        return 1 + min(lag, math.ceil(self.pool.capacity / self.batch_size))

    # ---- making offspring -------------------------------------------------------------------------

    def _make(self) -> None:
        """Start batches of offspring while the archive allows more in flight and the learner keeps up."""
        B = self.batch_size
        while True:
            fresh = self.batches_made == 0
            if not fresh and self.state.generation == 0:  # nothing to select from before the first block is in
                return
            in_flight = len(self.finished) + len(self.making)
            if in_flight >= self.batches_allowed() or self._may_make() < B or self._learner_behind():
                return
            start = time.perf_counter()
            # One greedy actor per learner state: batches made before the next train() give its slot to PG.
            with_actor = self.actor_version < self.trains_sent
            offspring = make_offspring(self.state, self.policy, self.learner, self.batches_made, with_actor=with_actor)
            if "actor" in offspring.groups:
                self.actor_version = self.trains_sent
            keys = policy_keys(self.state.keys(self.batches_made)[2], B)
            self.making.append(Making(offspring, keys, self.state.generation, self.trains_sent, self.batches_made))
            self.batches_made += 1
            self.times["select"] += time.perf_counter() - start

    def _learner_behind(self) -> bool:
        """Whether more than one block's train() is still to run (finished ones are collected here)."""
        if self.trains:
            done, self.trains = ray.wait(self.trains, num_returns=len(self.trains), timeout=0)
            for metrics in self._from_learner(done) or []:
                self.learner_metrics = metrics
                self.learner_seconds += metrics["train_seconds"]
        return len(self.trains) > 1

    def _from_learner(self, refs: list[ray.ObjectRef]) -> list | None:
        """`ray.get(refs)` of learner calls; None if the learner was lost, after it is restored."""
        try:
            return ray.get(refs)
        except ray.exceptions.RayActorError as err:
            self._learner_lost(err)
            return None

    def _learner_lost(self, err: Exception) -> None:
        """The learner's process or node was lost: it is restored from the last checkpoint, and its calls in
        flight are given up (the batches it was making are dropped: they were never evaluations)."""
        self._collect_writes(wait=True)  # the restart reads the newest checkpoint from disk
        restart = self.state.learner_lost(err)
        self.learner_steps_lost += restart.steps_lost
        self.trains_sent = restart.generation  # the restored state has seen the train() calls up to its checkpoint
        self.making, self.trains, self.adds, self.pending_checkpoint = [], [], [], None
        self.actor_version = -1

    def _submit(self, wait: bool) -> None:
        """Hand the batches whose offspring are all made to the pool, in the order they were made (the
        learner makes them in that order too); with `wait`, wait for the first one if it is not ready."""
        while self.making:
            making = self.making[0]
            pending = making.offspring.pending
            if pending and ray.wait(pending, num_returns=len(pending), timeout=0)[1]:
                if not wait:
                    return
                start = time.perf_counter()
                ray.wait(pending, num_returns=len(pending))
                self.times["vary"] += time.perf_counter() - start
                wait = False
            if pending and self._from_learner(pending) is None:
                return  # the learner was lost: every batch in the making is dropped
            self.making.pop(0)
            groups, parent_ids = making.offspring.wait()
            ids = np.arange(self.next_id, self.next_id + self.batch_size)
            self.next_id += self.batch_size
            genotypes = np.concatenate(list(groups.values())).astype(np.float32)
            origins = [o for o, v in groups.items() for _ in range(len(v))]
            parents = np.concatenate(list(parent_ids.values()))
            for i, genotype, origin, parent, key in zip(ids.tolist(), genotypes, origins, parents, making.keys):
                self.episodes[i] = InFlight(genotype, origin, parent, key, making.archive_generation,
                                            making.learner_version, making.batch)
            self.finished[making.batch] = []
            self.pool.submit(ids, genotypes, making.keys)

    # ---- the loop ---------------------------------------------------------------------------------

    def run(self) -> str:
        """Blocks until a budget is reached; returns what stopped the run."""
        self.session_start = self.block_start = time.perf_counter()
        try:
            reason = self._run()
            self._finish()
            return reason
        finally:  # an interrupted run's own checkpoint is written after these
            concurrent.futures.wait(self.writes)
            self.writer.shutdown()

    def _run(self) -> str:
        calls = None
        reason = None
        per_call = self.config.evaluation.chunk_steps * self.chunks * self.pool.num_slots
        while reason is None:
            self._make()
            self._submit(wait=calls is None and not self.pool.outstanding)
            if calls is None:
                if self.pool.outstanding:
                    calls = self.pool.start(self.chunks)
                    continue
                reason = self._idle()
                continue
            start = time.perf_counter()
            busy = len(calls)
            finished, rows = self.pool.collect(calls)
            self.times["evaluate"] += time.perf_counter() - start
            self.slot_steps += busy * per_call
            self._submit(wait=False)
            calls = self.pool.start(self.chunks) if self.pool.outstanding else None  # the workers go on
            self._write_ready_checkpoint()
            if self.learner is not None and rows:
                self.adds.append(self.learner.add_rows.remote(rows))
            for i, fitness, descriptor, length in zip(*finished):
                episode = self.episodes.pop(i)
                self.finished[episode.batch].append((episode, float(fitness), descriptor, int(length)))
            self.state.add_transitions(int(np.sum(finished.episode_lengths)))  # sent with their rows, above
            while self.finished and len(next(iter(self.finished.values()))) == self.batch_size and reason is None:
                self._block()
                reason = self.state.done()
        return reason

    def _idle(self) -> str | None:
        """Nothing is evaluating: wait for the learner if it holds things up, or say why the run ends."""
        behind = self._learner_behind()  # collects the trains that finished
        pending = [ref for m in self.making for ref in m.offspring.pending] + self.trains
        if pending:
            start = time.perf_counter()
            ray.wait(pending, num_returns=1)
            self.times["learn" if not self.making else "vary"] += time.perf_counter() - start
            return None
        if self.making or (self._may_make() >= self.batch_size and not behind):
            return None
        return self.state.done() or f"the time limit ({self.config.budget.time_limit})"  # budget used, block unfilled

    def _block(self) -> None:
        """The oldest batch, all evaluated: one insert, one train() queued, a metrics row, a checkpoint."""
        state, g = self.state, self.state.generation
        block = self.finished.pop(next(iter(self.finished)))
        block.sort(key=lambda e: ORIGINS.index(e[0].origin))  # grouped by origin, in ORIGINS order
        episodes = [e[0] for e in block]
        groups = {o: np.stack([e.genotype for e in episodes if e.origin == o])
                  for o in ORIGINS if any(e.origin == o for e in episodes)}
        parent_ids = {o: np.stack([e.parents for e in episodes if e.origin == o]) for o in groups}
        evaluation = Evaluation(np.array([e[1] for e in block], np.float32), np.stack([e[2] for e in block]),
                                np.array([e[3] for e in block], np.int32))
        start = time.perf_counter()
        columns = insert_offspring(state, g, groups, parent_ids, evaluation, np.stack([e.key for e in episodes]), None)
        self.times["insert"] += time.perf_counter() - start
        start = time.perf_counter()
        if self.learner is not None:
            if self.adds:
                done, self.adds = ray.wait(self.adds, num_returns=len(self.adds), timeout=0)
                self._from_learner(done)  # an add that failed for another reason fails the run here
            self.trains.append(self.learner.train.remote())
            self.trains_sent += 1
            self._learner_behind()  # collects the metrics of trains that finished
        self.times["learn"] += time.perf_counter() - start
        now = time.perf_counter()
        seconds, self.block_start = now - self.block_start, now
        env_steps = int(evaluation.episode_lengths.sum())
        columns.update(self._staleness(g, episodes))
        columns.update(M.learner_columns(self.learner_metrics) if self.learner_metrics else {})
        columns.update({M.ENV_STEPS: env_steps, M.ENV_STEPS_PER_S: M.rate(env_steps, seconds),
                        M.SLOT_OCCUPANCY: env_steps / self.slot_steps if self.slot_steps else None,
                        M.LEARNER_BUSY: M.rate(self.learner_seconds, seconds),
                        M.LEARNER_STEPS_LOST: self.learner_steps_lost})
        phases = {phase: self.times[phase] for phase in ("select", "vary", "evaluate", "insert", "learn", "checkpoint")}
        self.times.clear()
        self.slot_steps, self.learner_seconds, self.learner_steps_lost = 0, 0.0, 0
        state.close_generation(columns, seconds, phases, checkpoint=False)
        if state.checkpoint_due():
            # The learner's part comes after this block's train(); one not written by then is replaced.
            self.pending_checkpoint = state.start_checkpoint()

    @staticmethod
    def _staleness(g: int, episodes: list[InFlight]) -> dict:
        archive = np.array([g - e.archive_generation for e in episodes if e.origin != "init"], np.int64)
        learner = np.array([g - e.learner_version for e in episodes if e.origin in ("pg", "actor")], np.int64)
        return {M.STALENESS_P50: float(np.median(archive)) if len(archive) else 0.0,
                M.STALENESS_MAX: int(archive.max()) if len(archive) else 0,
                M.STALENESS_ARCHIVE: np.bincount(archive).tolist() if len(archive) else [],
                M.STALENESS_LEARNER: np.bincount(learner).tolist() if len(learner) else []}

    def _write_ready_checkpoint(self, wait: bool = False) -> None:
        """Hand the pending checkpoint to the writer thread once the learner's part of it is ready (with
        `wait`: wait for it, and for the writer). The loop thread spends no time on files or fsyncs."""
        self._collect_writes(wait=False)
        if self.pending_checkpoint is not None:
            ref = self.pending_checkpoint[1]
            if ref is not None and not wait and not ray.wait([ref], timeout=0)[0]:
                return  # the learner is still training this block: written when it is done, or replaced
            start = time.perf_counter()
            if ref is not None and self._from_learner([ref]) is None:
                return  # the learner was lost before it gave this block's state: the next checkpoint will do
            self.writes.append(self.writer.submit(self.state.write_checkpoint, *self.pending_checkpoint))
            self.pending_checkpoint = None
            self.times["checkpoint"] += time.perf_counter() - start
        if wait:
            self._collect_writes(wait=True)

    def _collect_writes(self, wait: bool) -> None:
        """Checkpoint writes that ended (all of them, with `wait`); a write that failed fails the run here."""
        if wait:
            concurrent.futures.wait(self.writes)
        done = [w for w in self.writes if w.done()]
        self.writes = [w for w in self.writes if not w.done()]
        for write in done:
            write.result()

    def _finish(self) -> None:
        """The learner's calls done and the run's state checkpointed; unfinished episodes are dropped."""
        if self.learner is not None:
            self._from_learner(self.adds + self.trains)
        self.pending_checkpoint = self.state.start_checkpoint()
        self._write_ready_checkpoint(wait=True)
        dropped = self.batch_size * (len(self.finished) + len(self.making))
        if dropped:
            log.info("%d offspring made but not inserted are dropped (not counted as evaluations)", dropped)
