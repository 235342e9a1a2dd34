"""The `device` pipeline: each generation one program on this process's one device (`evaluators.generation`),
no Ray, nothing through an object store.

    dispatch  generation g + 1, its state donated, before generation g's report is read: the device never waits
              for the host (on an accelerator; a CPU's backend would queue the read behind generation g + 1)
    read      g's report, the one read of a generation (under `jax.transfer_guard("disallow")`): its offspring's
              results, kilobytes, and the genotypes of the elites its mirror took
    row       the generation's metrics row (the mirror's metrics)
    checkpoint every `checkpoint.every` generations, on a thread: the counters, the learner's state and its
              replay's rows added since the last (copied on the device before the next generation took them),
              and the reports since the last checkpoint, their outbox
    archive   then, on that thread, the outbox's added elites posted to the archive service, the durable store
              of record: one insert per generation, request id RUN:GENERATION, so a resend is applied once

So the archive never holds a generation its checkpoint does not. Resume (also after kill -9): the checkpoint's
counters, learner and replay, its outbox posted again (a landed insert is answered as a duplicate), the mirror
read back from the archive: the state the run had at the checkpoint, from which the generations after it run
again as they ran before. A run whose archive other runs write too (`--archive`) reads it back into the mirror
every `archive.refresh_seconds`.
"""

from __future__ import annotations

import concurrent.futures
import functools
import logging
import time

import jax
import jax.numpy as jnp
import numpy as np

from archive_store import mirror as mirrors
from archive_store.archive import ORIGINS, Status
from archive_store.tessellation import Tessellation
from evaluators.evaluation import EvaluatorConfig
from evaluators.generation import GenerationSpec, initial_state, merge_mirror
from evaluators.rollout import build_episode
from learner.emitters import Emitters
from learner.gac import Learner
from learner.replay import Batch, newest_rows, rows_bucket
from learner.runtime import faults, transfers
from learner.runtime.programs import compiled
from services.run import metrics as M
from services.run.budget import budget_reached
from services.run.offspring import batch_split
from services.run.state import RunState, interrupts_between_generations, saved_learner_state

log = logging.getLogger("gacqd.run")
_ELITE_FIELDS = ("fitness", "descriptors", "origin", "parents", "eval_key", "cell", "ids")


class DeviceLoop:
    """The `device` pipeline over the archive service (`state.archive`); it builds its own episode, learner
    and program (module docstring)."""

    def __init__(self, state: RunState, pool=None, learner=None):
        self.state, config = state, state.config
        evaluator = EvaluatorConfig(config.task.name, config.task.episode_length, config.policy_spec,
                                    stochastic=config.stochastic_evaluation, start_key=config.start_key)
        episode = build_episode(evaluator)
        self.learner = (Learner(config.learner.for_batch(config.batch_size), episode.policy.obs_size,
                                episode.policy.action_size) if config.needs_learner else None)
        v = config.variation
        emitters = Emitters(episode.policy, batch_split(config), v.iso_sigma, v.line_sigma, self.learner)
        info = state.archive.info()
        cells = mirrors.DeviceCells.of(Tessellation.from_dict(info["tessellation"]))
        self.spec = GenerationSpec(episode, emitters, cells, float(info["qd_offset"]),
                                   self.learner.config.num_loops if self.learner else 0, start_key=evaluator.start_key)
        self.outbox: list[dict] = []  # the reports since the last checkpoint, posted once it is written
        state.checkpoint_extra = lambda: {"outbox": list(self.outbox)}
        state.learner_part = self._learner_part if self.learner is not None else None
        self.device = None  # the GenerationState
        self.program = None  # the generation, compiled
        self.heads: dict = {}  # n -> the first n genotypes of a report, compiled
        self.clock = 0.0  # when the last report was taken (perf_counter)
        self.snapshot = None  # the learner's state copied for the checkpoint due at the next report
        self.dispatched = state.generation
        self.dispatch_wait = 0.0  # seconds the last dispatch took (the device busy with the one before)
        # read a generation's report while the next runs: on an accelerator; a CPU's backend queues the read behind
        # the next generation's run, so there the host reads each report before it dispatches the next
        self.overlap = jax.default_backend() != "cpu"
        # the posts to the archive and the checkpoints' writes, in order, on one thread
        self.writer = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="archive-posts")
        self.writes: list[concurrent.futures.Future] = []
        self.copy = None  # a copy of the learner state but its replay, compiled
        self.rows = None  # a chunk of the replay's newest rows (the chunk's position from the newest), compiled
        self.chunk = 0  # its rows: those of a generation, rounded up to a power of two (at most the capacity)
        self.snapshot_at = state.generation  # the generations the last snapshot (or checkpoint) holds
        self._merge = jax.jit(merge_mirror, donate_argnums=0)
        self.refreshed = time.monotonic()
        for record in state.loop_state.get("outbox", []):  # the checkpoint's, perhaps not all posted before the stop
            self._post(record)

    @staticmethod
    def describe(config) -> str:
        t = config.task
        loops = config.learner.for_batch(config.batch_size).num_loops
        learner = (f", its learner's {loops:,} loops and PG variation inside"
                   if config.needs_learner else "")
        return (f"the {t.name} generation as one program ({config.batch_size} policies x {t.episode_length} "
                f"steps{learner})")

    # ---- start: the ledger, the device state, the program --------------------------------------

    def _initial_state(self):
        """The archive's elites as the mirror, the learner's state of the checkpoint (or a fresh one)."""
        c, archive = self.state.config, self.state.archive
        info = archive.info()
        rows = archive.query(top=info["num_cells"], genotypes=True)
        transfers.count(transfers.TO_DEVICE, rows)
        mirror = mirrors.from_rows(rows, info["num_cells"], info["genotype_size"], info["descriptor_size"])
        learner_state = None
        if self.learner is not None:
            learner_state = self.learner.init(jax.random.PRNGKey(c.seed))
            checkpoint, replay = self.state.restored
            if checkpoint is not None and "learner" in checkpoint:
                saved = saved_learner_state(checkpoint, replay, learner_state)
                # committed to the device, as the fresh state is: the compiled program's cache key tells committed
                # arguments from uncommitted ones (a resume compiled the generation again: 19 s of a tiny run's 22)
                learner_state = transfers.to_device(saved if replay is not None else
                                                    saved._replace(replay=learner_state.replay),
                                                    jax.tree.leaves(learner_state)[0].sharding)
        return initial_state(self.spec, mirror, learner_state, self.state.generation, c.seed)

    def compile(self) -> dict[str, float]:
        """The device state, then the generation's program, compiled ahead (or loaded from the cache)."""
        start = time.perf_counter()
        self.device = self._initial_state()
        jax.block_until_ready(self.device)
        seconds = {"state": time.perf_counter() - start}
        start = time.perf_counter()
        self.program = compiled(self.spec.program(), self.device)
        seconds["generation"] = time.perf_counter() - start
        # the first n rows of the report's genotypes, for n a power of two up to all of them: the host reads as many
        # as were added, with no program compiled in the loop
        shape = self.program.out_info[1].genotypes
        sizes = sorted({min(1 << k, shape.shape[0]) for k in range(shape.shape[0].bit_length() + 1)})
        self.heads = {n: jax.jit(lambda rows, n=n: rows[:n]).lower(shape).compile() for n in sizes}
        if self.learner is not None:  # the checkpoints' copy: the learner state, the replay's newest rows by chunks
            c, state = self.state.config, self.device.learner
            self.chunk = rows_bucket(c.batch_size * c.task.episode_length, c.learner.replay_capacity)
            self.copy = jax.jit(lambda s: jax.tree.map(jnp.copy, s)).lower(state._replace(replay=None)).compile()
            chunk = functools.partial(newest_rows, count=self.chunk)
            self.rows = jax.jit(lambda replay, skip: chunk(replay, skip=skip)).lower(
                state.replay, jax.ShapeDtypeStruct((), jnp.int32)).compile()

        return seconds

    # ---- the loop ---------------------------------------------------------------------------------

    def run(self) -> str:
        """Generations until a budget is reached; returns what stopped the run. Ctrl-C (SIGTERM) stops it between
        two generations, once the one on its way is taken, so the checkpoint that follows has it (a dispatch or a
        report half taken would leave the device state or the ledger ahead of the counters)."""
        pending = None
        self.clock = time.perf_counter()
        try:
            with interrupts_between_generations() as interrupted, jax.transfer_guard("disallow"):
                try:
                    while self._may_dispatch() and not interrupted():
                        self._refresh_mirror()
                        start = time.perf_counter()
                        self.device, report = self.program(self.device)
                        self.dispatch_wait = time.perf_counter() - start  # a device still busy can hold the call
                        self.dispatched += 1
                        due = self._snapshot_if_due()
                        taking, pending = pending, (report, *due)
                        if taking is not None:
                            self._take(*taking)
                        if not self.overlap:
                            taking, pending = pending, None
                            self._take(*taking)
                finally:
                    if pending is not None:
                        self._take(*pending)
                    if self.state.checkpointed != self.state.generation:  # the generations since, and their posts
                        self._checkpoint(None)
        finally:
            self._wait_writes(shutdown=True)
        return self.state.done() or "the budget"

    def _may_dispatch(self) -> bool:
        """Whether the generation after those dispatched stays within the budget (its time as of now)."""
        return budget_reached(self.state.config, self.dispatched, self.dispatched * self.state.config.batch_size,
                              self.state.elapsed) is None

    def _snapshot_if_due(self) -> tuple[bool, object]:
        """Whether a checkpoint is due once the generation just dispatched is read, and then a copy of the learner's
        state after it (the next generation takes the state)."""
        if not self.state.checkpoint_due(self.dispatched):
            return False, None
        generations, self.snapshot_at = self.dispatched - self.snapshot_at, self.dispatched
        return True, self._copy_learner(generations) if self.learner is not None else None

    def _take(self, report, checkpoint: bool, snapshot) -> None:
        """Read a generation's report (the blocking read), journal it, post its elites, write its row."""
        start = time.perf_counter()
        small = transfers.to_host(report._replace(genotypes=None))
        added = int(small.num_added)
        head = next((n for n in self.heads if n >= added), None) if added else None
        genotypes = (transfers.to_host(self.heads[head](report.genotypes))[:added] if head
                     else np.zeros((0, report.genotypes.shape[1]), np.float32))
        waited = time.perf_counter() - start
        rows = small.added[:added]
        record = {"generation": int(small.generation),
                  "origin_counts": np.bincount(small.origin, minlength=len(ORIGINS)),
                  "added_counts": np.bincount(small.origin[rows], minlength=len(ORIGINS)),
                  "env_steps": int(np.sum(small.length)), "genotypes": genotypes,
                  **{f: np.asarray(getattr(small, f))[rows] for f in _ELITE_FIELDS},
                  "archive": {k: int(v) if k == M.NUM_ELITES else float(v)
                              for k, v in small.archive._asdict().items()},
                  "losses": {k: float(v) for k, v in small.losses.items()}, "replay_size": int(small.replay_size)}
        self.outbox.append(record)
        now = time.perf_counter()
        seconds, self.clock = now - self.clock, now
        # evaluate: the device's time the host waited for (the read, and a dispatch held by the generation before)
        self._close(record, phases={"evaluate": waited + self.dispatch_wait, "insert": now - start - waited},
                    seconds=seconds)
        self.dispatch_wait = 0.0
        if checkpoint:
            self._checkpoint(snapshot)

    def _post(self, record: dict) -> None:
        """A generation's added elites to the archive service (a resend of a landed one is answered as before)."""
        if not len(record["ids"]):
            return
        reply = self.state.archive.insert(
            record["genotypes"], record["fitness"], record["descriptors"], record["origin"].astype(np.uint8),
            request_id=f"{self.state.run_id}:{record['generation']}",
            metadata={"generation": record["generation"], "parents": record["parents"].astype(np.int64),
                      "eval_key": record["eval_key"]})
        faults.point("inserted", record["generation"])
        agree = (reply["status"] <= Status.IMPROVED) & (reply["cells"] == record["cell"])
        if not np.all(agree):
            log.warning("the archive decided %d of %d elites of generation %d otherwise than the device mirror "
                        "(another writer, or a CVT cell at float32's rounding): the mirror is read back from the "
                        "archive at the next start or refresh", int(np.sum(~agree)), len(agree), record["generation"])

    def _close(self, record: dict, checkpoint: bool = False, phases: dict | None = None, seconds: float = 0.0) -> None:
        """The generation's metrics row."""
        columns = {}
        for code, origin in enumerate(ORIGINS):
            if record["origin_counts"][code]:
                columns[M.offspring(origin)] = int(record["origin_counts"][code])
                columns[M.added(origin)] = int(record["added_counts"][code])
        columns[M.ENV_STEPS] = record["env_steps"]
        if self.learner is not None:
            columns.update(M.learner_columns(record["losses"]))
            columns[M.REPLAY_SIZE] = record["replay_size"]
            self.state.add_transitions(record["env_steps"])  # the rows the generation added to the replay
        phases = {"evaluate": 0.0, "insert": 0.0, **(phases or {}), "checkpoint": 0.0}
        self.state.close_generation(columns, seconds, phases, checkpoint=checkpoint, archive=record["archive"])

    def _refresh_mirror(self) -> None:
        """With an archive that other runs write too, read it back into the mirror (its fitter elites win)
        every `archive.refresh_seconds`."""
        every = self.state.config.archive.refresh_seconds
        if not self.state.archive_shared or every <= 0 or time.monotonic() - self.refreshed < every:
            return
        self.refreshed = time.monotonic()
        self._wait_writes()  # this run's own posts first
        info = self.state.archive.info()
        rows = self.state.archive.query(top=info["num_cells"], genotypes=True)
        transfers.count(transfers.TO_DEVICE, rows)
        other = mirrors.from_rows(rows, info["num_cells"], info["genotype_size"], info["descriptor_size"])
        self.device = self._merge(self.device, other)

    # ---- checkpoints ---------------------------------------------------------------------------------

    def _learner_part(self, new_rows: int):
        """The learner's part of a checkpoint, read on the writer's thread: the copy made for it, or (a stop's
        checkpoint, nothing in flight) a copy of the state now; the last `new_rows` rows of its replay's copy."""
        copy = self.snapshot
        if copy is None:
            if self.copy is None:  # stopped before the programs were compiled
                return None
            copy = self._copy_learner(self.state.generation - self.snapshot_at)
            self.snapshot_at = self.state.generation

        def fetch() -> dict:
            state, chunks = transfers.to_host(copy)
            held = sum(len(c.rewards) for c in chunks)
            if new_rows > held:
                raise RuntimeError(f"{new_rows:,} rows since the last checkpoint, its copy holds {held:,}")
            rows = [np.concatenate(x)[held - new_rows:] for x in zip(*chunks)] if new_rows else None
            return {"state": state, "replay_rows": Batch(*rows) if rows else None}

        return fetch

    def _copy_learner(self, generations: int):
        """A copy on the device of the learner state now and of the rows its replay took over the last
        `generations` generations (at most B x T each), in chunks, oldest first (at most the capacity)."""
        c, state = self.state.config, self.device.learner
        rows = min(generations * c.batch_size * c.task.episode_length, c.learner.replay_capacity)
        skips = [k * self.chunk for k in reversed(range(-(-rows // self.chunk)))]
        return self.copy(state._replace(replay=None)), [self.rows(state.replay, jax.device_put(np.int32(skip)))
                                                        for skip in skips]

    def _checkpoint(self, snapshot) -> None:
        """A checkpoint of the generations taken (its learner part `snapshot`, or a copy of now), then the posts of
        its outbox, on the writer's thread."""
        start = time.perf_counter()
        self.snapshot = snapshot
        try:
            checkpoint, learner_part = self.state.start_checkpoint()
        finally:
            self.snapshot = None
        posts, self.outbox = self.outbox, []

        def write() -> None:
            self.state.write_checkpoint(checkpoint, learner_part)
            for record in posts:
                self._post(record)

        self._wait_writes()  # the checkpoint before: one at a time, so slow writes hold the loop, not its memory
        self.writes.append(self.writer.submit(write))
        self.state.elapsed += time.perf_counter() - start

    def _wait_writes(self, shutdown: bool = False) -> None:
        """The checkpoints and posts sent so far: one that failed fails the run here."""
        concurrent.futures.wait(self.writes)
        for done in self.writes:
            done.result()
        self.writes = []
        if shutdown:
            self.writer.shutdown()

    # ---- for tests and benchmarks -------------------------------------------------------------------

    def mirror_rows(self) -> dict:
        """The device mirror's elites, as host arrays by cell (filled cells only)."""
        m = jax.device_get(self.device.mirror)
        cells = np.flatnonzero(m.ids >= 0)
        return {"cells": cells, **{f: np.asarray(getattr(m, f))[cells] for f in
                                   ("genotypes", "fitness", "descriptors", "ids", "origin")}}
