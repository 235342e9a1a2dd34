"""The `tick` pipeline: the GAC loop as one device-resident program (`evaluators.tick`), in this process, on
its one device (no Ray: nothing goes through an object store).

    dispatch  tick k + 1, its state donated, before tick k's report is read: the device does not wait
    read      tick k's report: the one blocking read of a tick, under `jax.transfer_guard("disallow")`, so
              nothing else moves between host and device while the run runs (checkpoints copy the learner's
              state on the device and read it on their own thread)
    ledger    the report appended (fsync) to the run's ledger (`RUN_DIR/ledger/`) before anything else
    archive   its added elites sent to the archive service, the durable store of record: one insert per tick
              of insertion, request id RUN:o<its first offspring number>, so a resend is applied once
    rows      a metrics row each B evaluations (a generation, as in the other pipelines); a checkpoint
              every `checkpoint.every` of them (counters, the learner's networks, the ledger's position)

Resume (also after kill -9): the checkpoint's counters and learner state, then every ledger record after it
sent to the archive again (it answers a repeat from its memory of request ids) and counted, then the mirror
read back from the archive. Offspring queued or running at the stop are dropped (never counted, never
inserted); every offspring the ledger holds is counted once and inserted once. A run whose archive other
runs also write (`--archive`) reads it back into the mirror every `archive.refresh_seconds`.
"""

from __future__ import annotations

import concurrent.futures
import glob
import logging
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from archive_store import mirror as mirrors
from archive_store.archive import ORIGINS, Status
from archive_store.journal import Journal, read_records
from archive_store.serialization import pack, unpack_trusted
from archive_store.tessellation import Tessellation
from evaluators.evaluation import EvaluatorConfig
from evaluators.rollout import build_episode
from evaluators.tick import Tick, TickSpec
from learner import transfers
from learner.emitters import Emitters
from learner.gac import Learner
from services.run import metrics as M
from services.run.offspring import batch_split
from services.run.state import RunState, saved_learner_state

log = logging.getLogger("gacqd.run")
EVAL_STREAM, MAKE_STREAM = 2**32 - 2, 2**32 - 3  # fold_in streams of the run's seed (START_STREAM is 2**32 - 1)


class Ledger:
    """The run's outbox: every tick's report, journaled before the archive sees it, in files `ledger-SEQ.log`
    (SEQ the first record's), a new file from each checkpoint on, so the files a checkpoint covers can go."""

    def __init__(self, folder: str):
        self.folder = folder
        os.makedirs(folder, exist_ok=True)
        self.seq = max((r["seq"] for r in self.records_after(-1)), default=0)
        self._journal: Journal | None = None

    def _files(self) -> list[tuple[int, str]]:
        paths = glob.glob(os.path.join(self.folder, "ledger-*.log"))
        return sorted((int(os.path.basename(p)[7:-4]), p) for p in paths)

    def records_after(self, seq: int) -> list[dict]:
        """The intact records after `seq`, in order (a torn last record, as a kill leaves it, is not one)."""
        records = []
        for _, path in self._files():
            payloads, _ = read_records(path)
            records += [r for r in map(unpack_trusted, payloads) if r["seq"] > seq]
        return records

    def append(self, record: dict) -> None:
        if self._journal is None:
            self._journal = Journal(os.path.join(self.folder, f"ledger-{self.seq + 1:012d}.log"))
        self.seq += 1
        self._journal.append(pack({**record, "seq": self.seq}))

    def rotate(self) -> None:
        """The next record starts a file of its own."""
        if self._journal is not None:
            self._journal.close()
            self._journal = None

    def drop_through(self, seq: int) -> None:
        """Remove the files whose records all are at or before `seq` (a checkpoint covers them)."""
        files = self._files()
        for (_, path), following in zip(files, [f[0] for f in files[1:]] + [math.inf]):
            if following - 1 <= seq and (self._journal is None or path != self._journal.path):
                os.remove(path)

    def close(self) -> None:
        self.rotate()


class Generation:
    """What the reported offspring of the generation being filled add up to (kept in checkpoints)."""

    def __init__(self, saved: dict | None = None):
        saved = saved or {}
        self.count = saved.get("count", 0)
        self.offspring = saved.get("offspring", {})  # by origin
        self.added = saved.get("added", {})
        self.env_steps = saved.get("env_steps", 0)
        self.staleness = list(saved.get("staleness", []))  # evaluations
        self.learner_staleness = list(saved.get("learner_staleness", []))  # loops, PG offspring and the actor
        self.tick = dict(saved.get("tick", {}))  # sums of the ticks read while it filled

    def state(self) -> dict:
        return {"count": self.count, "offspring": self.offspring, "added": self.added, "env_steps": self.env_steps,
                "staleness": self.staleness, "learner_staleness": self.learner_staleness, "tick": self.tick}


class TickLoop:
    """The `tick` pipeline over the archive service (`state.archive`); it builds its own episode, learner and
    programs (module docstring)."""


    def __init__(self, state: RunState, pool=None, learner=None):
        self.state, self.config = state, state.config
        config, e = state.config, state.config.evaluation
        evaluator = EvaluatorConfig(config.task.name, config.task.episode_length, config.policy_spec,
                                    stochastic=config.stochastic_evaluation, start_key=config.start_key)
        episode = build_episode(evaluator)
        self.learner = (Learner(config.learner, episode.policy.obs_size, episode.policy.action_size)
                        if config.needs_learner else None)
        emitters = Emitters(batch_split(config), config.variation.iso_sigma, config.variation.line_sigma, self.learner)
        info = state.archive.info()
        self.tessellation = Tessellation.from_dict(info["tessellation"])
        self.spec = TickSpec(episode, emitters, mirrors.DeviceCells.of(self.tessellation), float(info["qd_offset"]),
                             e.slots, e.chunk_steps, e.slots_per_evaluation, e.report_elites,
                             start_key=evaluator.start_key)
        self.programs = Tick(self.spec)
        self.ledger = Ledger(state.run.ledger)
        saved = state.loop_state
        self.session = saved.get("session", -1) + 1
        self.made = saved.get("made", 0)
        self.generation = Generation(saved.get("generation"))
        self.ledger_seq = saved.get("ledger_seq", 0)
        # the run's wall-clock (over its sessions, compiles left out) at the last generation closed and at the last
        # report taken: the rows of a report that closes several generations share its time out between them
        self.closed_at = state.elapsed
        self.taken_at = saved.get("taken_at", state.elapsed)
        state.checkpoint_extra = self._checkpoint_extra
        state.learner_part = self._learner_part if self.learner is not None else None
        self.compiled: dict = {}
        self.device = None  # the TickState
        self.live_slots = self.spec.batch_size
        self.fetches = 0
        self.ticks = 0
        self.mismatches = 0
        self.times = {"evaluate": 0.0, "insert": 0.0, "checkpoint": 0.0}
        self.session_start, self.session_offset = time.perf_counter(), self.taken_at
        self.writer = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="checkpoint")
        self.writes: list[concurrent.futures.Future] = []
        self._copy = jax.jit(lambda tree: jax.tree.map(jnp.copy, tree))
        self.shared = state.archive_shared
        self.refreshed = time.monotonic()
        self.replaying = True
        self._replay_ledger()
        self.replaying = False
        self.session_offset = self.taken_at

    @staticmethod
    def describe(config) -> str:
        t, e = config.task, config.evaluation
        learner = " with the learner's updates and PG variation inside" if config.needs_learner else ""
        return (f"the {t.name} streaming tick (up to {e.slots} slots x {e.chunk_steps} steps, episodes of "
                f"{t.episode_length}){learner}")

    # ---- start: the ledger, the device state, the programs ------------------------------------------

    def _replay_ledger(self) -> None:
        """Send the records after the checkpoint to the archive again (a repeat is applied once) and count them."""
        records = self.ledger.records_after(self.ledger_seq)
        if records:
            log.info("the ledger holds %d reports after the checkpoint: sent to the archive again and counted",
                     len(records))
        for record in records:
            self._apply(record)
            self.ledger_seq = record["seq"]

    def _initial_state(self):
        """The device state of this session: the archive's elites as the mirror, the learner's state of the
        checkpoint (or a fresh one), empty slots and ring, offspring numbers going on from the run's."""
        c, info = self.config, self.state.archive.info()
        rows = self.state.archive.query(top=info["num_cells"], genotypes=True)
        transfers.count(transfers.TO_DEVICE, rows)
        mirror = mirrors.from_rows(rows, info["num_cells"], info["genotype_size"], info["descriptor_size"])
        learner_state = None
        if self.learner is not None:
            learner_state = self.learner.init(jax.random.PRNGKey(c.seed))
            checkpoint, replay_buffer = self.state.restored
            if checkpoint is not None and "learner" in checkpoint:
                saved = saved_learner_state(checkpoint, replay_buffer, learner_state)
                if saved.replay is None:
                    saved = saved._replace(replay=learner_state.replay)
                learner_state = transfers.to_device(saved)
        seed = jax.random.PRNGKey(c.seed)
        key = jax.random.fold_in(jax.random.fold_in(seed, MAKE_STREAM), self.session)
        done = self.state.evaluations + self.generation.count
        left = min(self._evaluations_left(done), 2**31 - 1 - max(done, self.made))
        return self.programs.init(key, jax.random.fold_in(seed, EVAL_STREAM), mirror, learner_state,
                                  jnp.asarray(left, jnp.int32), jnp.asarray(self.made, jnp.int32),
                                  jnp.asarray(done, jnp.int32))

    def _evaluations_left(self, done: int) -> int:
        b, B = self.config.budget, self.config.batch_size
        caps = ([math.ceil(b.evaluations / B) * B] if b.evaluations else []) + (
            [b.generations * B] if b.generations else [])
        return max(0, min(caps) - done) if caps else 2**31 - 1

    def compile(self) -> dict[str, float]:
        """The device state, then every program (each live-slot size's tick, the flush), compiled ahead."""
        start = time.perf_counter()
        self.device = self._initial_state()
        jax.block_until_ready(self.device)
        seconds = {"state": time.perf_counter() - start}
        start = time.perf_counter()
        for n, program in self.programs.programs().items():
            self.compiled[n] = program.lower(self.device).compile()
        self.compiled["flush"] = self.programs.flush.lower(self.device).compile()
        seconds["tick"] = time.perf_counter() - start
        return seconds

    # ---- the loop ---------------------------------------------------------------------------------

    def run(self) -> str:
        """Ticks until a budget is reached; returns what stopped the run. Ctrl-C (SIGTERM) takes the report
        already on its way before it stops, so the checkpoint that follows has it."""
        self.session_start = time.perf_counter()
        pending, reason, finished = None, None, False
        try:
            with jax.transfer_guard("disallow"):
                try:
                    while not finished:
                        reason = self._time_up()
                        if reason:
                            break
                        self._refresh_mirror()
                        program = self.compiled[self.spec.program_size(self.live_slots)]
                        self.device, result = program(self.device)
                        self.ticks += 1
                        if pending is not None:
                            finished = self._read(pending)
                        pending = result
                finally:
                    if pending is not None:
                        self._read(pending)
                    self._flush()
        finally:
            concurrent.futures.wait(self.writes)
            self.writer.shutdown()
            self.ledger.close()
        return reason or self.state.done() or "the budget"

    def _clock(self) -> float:
        """The run's wall-clock seconds now (its earlier sessions' included, compiles left out)."""
        return self.session_offset + time.perf_counter() - self.session_start

    def _time_up(self) -> str | None:
        b = self.config.budget
        return f"the time limit ({b.time_limit})" if self._clock() >= b.seconds else None

    def _read(self, result) -> bool:
        """Read a tick's result (the blocking read) and take its report; whether the run has finished."""
        start = time.perf_counter()
        result = transfers.to_host(result)
        self.fetches += 1
        self.times["evaluate"] += time.perf_counter() - start
        c = result.counters
        self.live_slots = int(result.live_slots)
        self.made = int(result.next_number)
        tick = {"ticks": 1, "fetched_bytes": transfers.nbytes(result),
                "slot_steps": int(result.slots) * self.spec.chunk_steps, "env_steps": int(result.env_steps),
                "loops": int(result.loops_run), "live_slots": self.live_slots,
                **{f"loss_{k}": float(v) for k, v in result.learner.items()}, "replay_size": int(result.replay_size)}
        self._take(result.report, tick)
        return int(c.made) >= int(c.make_limit) and int(c.reported) == int(c.made)

    def _flush(self) -> None:
        """The end of a session: what has finished is inserted and reported, as many reports as that takes
        (offspring still queued or running are dropped)."""
        while True:
            self.device, report = self.compiled["flush"](self.device)
            report = transfers.to_host(report)
            self.fetches += 1
            self._take(report, {})
            if not report.present.any():
                return

    def _take(self, report, tick: dict) -> None:
        """A tick's report into the ledger, then the archive and the counters."""
        rows = np.flatnonzero(report.present)
        fields = ("number", "origin", "parents", "key", "fitness", "descriptors", "length", "tick", "generation",
                  "status", "cell", "elite_id", "staleness", "learner_staleness")
        record = {"made": self.made, "rows": {f: np.asarray(getattr(report, f))[rows] for f in fields},
                  "genotypes": report.genotypes[report.genotype_row >= 0],
                  "genotype_rows": np.searchsorted(rows, report.genotype_row[report.genotype_row >= 0]),
                  "tick": tick, "at": self._clock()}
        if not len(rows) and not tick:
            return
        if len(rows):
            self.ledger.append(record)
            self.ledger_seq = self.ledger.seq
        self._apply(record)

    def _apply(self, record: dict) -> None:
        """A ledger record: its added elites to the archive, its offspring into the generation's counts, and
        the rows of the generations it fills."""
        rows, start = record["rows"], time.perf_counter()
        added = rows["status"] <= Status.IMPROVED
        genotypes = np.zeros((len(added), self.spec.episode.policy.genotype_size), np.float32)
        genotypes[record["genotype_rows"]] = record["genotypes"]
        for tick in np.unique(rows["tick"][added]):
            part = np.flatnonzero(added & (rows["tick"] == tick))
            self._insert(rows, genotypes, part)
        self.times["insert"] += time.perf_counter() - start
        self.made = max(self.made, int(record["made"]))
        g = self.generation
        for name, value in record["tick"].items():
            g.tick[name] = max(g.tick.get(name, 0), value) if name == "live_slots" else g.tick.get(name, 0) + value
        B, loops_per_generation = self.config.batch_size, max(self.config.learner.num_loops, 1)
        before, at = self.taken_at, float(record["at"])
        for i in range(len(added)):
            g = self.generation  # a new one after each close
            origin = ORIGINS[int(rows["origin"][i])]
            g.count += 1
            g.offspring[origin] = g.offspring.get(origin, 0) + 1
            g.added[origin] = g.added.get(origin, 0) + int(added[i])
            g.env_steps += int(rows["length"][i])
            if origin != "init":
                g.staleness.append(int(rows["staleness"][i]))
            if origin in ("pg", "actor"):
                g.learner_staleness.append(int(rows["learner_staleness"][i]))
            if g.count == B:
                self._close_generation(B, loops_per_generation, before + (i + 1) / len(added) * (at - before))
        self.taken_at = at

    def _insert(self, rows: dict, genotypes: np.ndarray, part: np.ndarray) -> None:
        """One tick's added elites into the archive service (a resend of a landed one is answered as before)."""
        request_id = f"{self.state.run_id}:o{int(rows['number'][part].min())}"  # offspring numbers are the run's
        reply = self.state.archive.insert(
            genotypes[part], rows["fitness"][part], rows["descriptors"][part], rows["origin"][part].astype(np.uint8),
            metadata={"generation": int(rows["generation"][part][0]), "parents": rows["parents"][part].astype(np.int64),
                      "eval_key": rows["key"][part]}, request_id=request_id)
        agree = (reply["status"] <= Status.IMPROVED) & (reply["cells"] == rows["cell"][part])
        if not np.all(agree):
            self.mismatches += int(np.sum(~agree))
            log.warning("the archive decided %d of %d elites otherwise than the device mirror (another writer, or a "
                        "CVT cell at float32's rounding): the mirror is read back from the archive at the next start "
                        "or refresh", int(np.sum(~agree)), len(part))

    def _close_generation(self, count: int, loops_per_generation: int, at: float) -> None:
        g, c = self.generation, self.config
        seconds, self.closed_at = at - self.closed_at, at
        columns = {M.offspring(o): n for o, n in g.offspring.items()}
        columns.update({M.added(o): n for o, n in g.added.items()})
        staleness = np.asarray(g.staleness, np.float64) / c.batch_size  # in generations, as async's
        learner = np.asarray(g.learner_staleness, np.float64) / loops_per_generation
        tick = g.tick
        columns.update({
            M.ENV_STEPS: g.env_steps, M.ENV_STEPS_PER_S: M.rate(tick.get("env_steps", 0), seconds),
            M.STALENESS_P50: float(np.median(staleness)) if len(staleness) else 0.0,
            M.STALENESS_MAX: float(staleness.max()) if len(staleness) else 0.0,
            M.STALENESS_MEAN: float(staleness.mean()) if len(staleness) else 0.0,
            M.STALENESS_ARCHIVE: np.bincount(staleness.astype(np.int64)).tolist() if len(staleness) else [],
            M.STALENESS_LEARNER: np.bincount(learner.astype(np.int64)).tolist() if len(learner) else [],
            M.SLOT_OCCUPANCY: tick["env_steps"] / tick["slot_steps"] if tick.get("slot_steps") else None,
            M.LIVE_SLOTS: tick.get("live_slots", self.live_slots), M.TICKS: tick.get("ticks", 0),
            M.BYTES_TO_HOST: tick.get("fetched_bytes", 0)})
        if self.learner is not None and tick.get("loops"):
            columns[M.CRITIC_LOSS] = tick.get("loss_critic_loss", 0.0) / tick["ticks"]
            if "loss_actor_loss" in tick:
                columns[M.ACTOR_LOSS] = tick["loss_actor_loss"] / tick["ticks"]
            if "loss_alpha" in tick:
                columns[M.ALPHA] = tick["loss_alpha"] / tick["ticks"]
        if self.learner is not None:
            columns[M.REPLAY_SIZE] = tick.get("replay_size", 0) // max(tick.get("ticks", 1), 1)
        phases = {"evaluate": self.times["evaluate"], "insert": self.times["insert"],
                  "checkpoint": self.times["checkpoint"]}
        self.times = {name: 0.0 for name in self.times}
        self.generation = Generation()
        self.state.close_generation(columns, seconds, phases, checkpoint=False, evaluations=count)
        if self.state.checkpoint_due() and not self.replaying:
            self._checkpoint()

    def _refresh_mirror(self) -> None:
        """With an archive that other runs write too, read it back into the mirror (its fitter elites win)
        every `archive.refresh_seconds`."""
        every = self.config.archive.refresh_seconds
        if not self.shared or every <= 0 or time.monotonic() - self.refreshed < every:
            return
        self.refreshed = time.monotonic()
        info = self.state.archive.info()
        rows = self.state.archive.query(top=info["num_cells"], genotypes=True)
        transfers.count(transfers.TO_DEVICE, rows)
        other = mirrors.from_rows(rows, info["num_cells"], info["genotype_size"], info["descriptor_size"])
        self.device = self.programs.refresh(self.device, other)

    # ---- checkpoints ---------------------------------------------------------------------------------

    def _checkpoint_extra(self) -> dict:
        return {"session": self.session, "made": self.made, "ledger_seq": self.ledger_seq,
                "generation": self.generation.state(), "taken_at": self.taken_at}

    def _learner_part(self, with_buffer: bool):
        """A copy of the learner's state on the device, now (before the next tick donates it), read by the
        checkpoint writer's thread."""
        state = self.device.learner if self.device is not None else None
        if state is None:
            return None
        copy = self._copy(state if with_buffer else state._replace(replay=None))

        def fetch() -> dict:
            host = transfers.to_host(copy)
            return {"state": host if with_buffer else host._replace(replay=None), "transitions_added": 0}

        return fetch

    def _checkpoint(self) -> None:
        start = time.perf_counter()
        checkpoint, learner_part = self.state.start_checkpoint()
        self.ledger.rotate()
        seq = self.ledger_seq

        def write() -> None:
            self.state.write_checkpoint(checkpoint, learner_part)
            self.ledger.drop_through(seq)

        for done in [w for w in self.writes if w.done()]:
            done.result()  # a write that failed fails the run here
        self.writes = [w for w in self.writes if not w.done()] + [self.writer.submit(write)]
        self.times["checkpoint"] += time.perf_counter() - start

    # ---- for tests and benchmarks -------------------------------------------------------------------

    def mirror_rows(self) -> dict:
        """The device mirror's elites, as host arrays by cell (filled cells only)."""
        m = jax.device_get(self.device.mirror)
        cells = np.flatnonzero(m.ids >= 0)
        return {"cells": cells, **{f: np.asarray(getattr(m, f))[cells] for f in
                                   ("genotypes", "fitness", "descriptors", "ids", "origin")}}
