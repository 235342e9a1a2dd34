"""The state of a run that every loop shares: its counters, its randomness, its metrics rows and checkpoints.

A loop (`services.run.pipelines`) runs generations and, for each, hands `close_generation` the columns it
measured; the run state adds the counters, the archive's metrics and the timings, writes the row and, every
`checkpoint.every` generations (or `checkpoint.every_seconds`), a checkpoint. Randomness is a pure function
of (seed, generation), so a resumed run needs no RNG state: `keys(g)`, `rng(g)` and the run's one start state
`config.start_key`. Transitions handed to the learner are counted (`transitions`): PG variation waits until
its replay holds a training batch, and each checkpoint saves the replay's rows added since the one before.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable

import jax
import ray

from learner.emitters import GenerationKeys, generation_keys
from learner.runtime import faults
from services.archive.client import ArchiveClient
from services.common.config import RunConfig
from services.run import metrics as M
from services.run.budget import budget_reached
from services.run.run_dir import RunDirectory

log = logging.getLogger("gacqd.run")


class RunState:
    """Counters, the metrics rows and the checkpoints of one run, over the archive and the learner service
    (the GAC learner or the single-policy trainer; None for MAP-Elites)."""

    def __init__(self, config: RunConfig, run: RunDirectory, run_info: dict, archive: ArchiveClient,
                 learner=None, on_generation: Callable[[dict], None] | None = None):
        self.config, self.run, self.run_id = config, run, run_info["run_id"]
        self.archive, self.learner = archive, learner
        self.on_generation = on_generation or (lambda row: None)
        self.generation = 0  # generations completed
        self.evaluations = 0
        self.elapsed = 0.0  # wall-clock seconds over every session of the run
        self.last_row: dict | None = None  # the metrics row of generation `generation - 1`
        # transitions appended to the learner's replay over the run (as the loops hand them on), and as of the last
        # checkpoint: the replay holds the last `replay_capacity` of them
        self.transitions = self.transitions_saved = 0
        self.checkpointed = None  # the generations the last checkpoint holds (None: none this session)
        self.loop_state: dict = {}  # what a loop keeps in the checkpoint beside the counters (`checkpoint_extra`)
        self.checkpoint_extra: Callable[[], dict] = dict
        self.on_checkpoint: Callable[[int], None] = lambda generations: None  # after each checkpoint is written
        # a loop whose learner lives in its own process (not a Ray actor) gives its part of a checkpoint: given the
        # replay's rows to save, a function returning what `LearnerService.state` returns
        self.learner_part: Callable[[int], Callable[[], dict]] | None = None
        self.restored: tuple[dict | None, object | None] = (None, None)  # the checkpoint `restore` read, its replay
        self.archive_shared = False  # a remote archive service (`--archive`), which other runs may write too
        self._last_checkpoint = time.monotonic()
        self._base_key = jax.random.PRNGKey(config.seed)

    # ---- randomness: a pure function of (seed, generation) ---------------------------------------

    def keys(self, generation: int) -> GenerationKeys:
        """A generation's keys (`learner.emitters.generation_keys`: random policies / GA, PG, evaluation,
        selection), the same in every loop."""
        return generation_keys(self._base_key, generation)

    # ---- the learner's replay ---------------------------------------------------------------------

    def add_transitions(self, count: int) -> None:
        """`count` transitions were sent to the learner (ahead of any call sent after this)."""
        self.transitions += int(count)

    @property
    def replay_rows(self) -> int:
        """The transitions the learner's replay holds."""
        return min(self.transitions, self.config.learner.replay_capacity)

    @property
    def replay_ready(self) -> bool:
        """Whether the learner's replay holds a training batch: until then PG variation and the greedy actor
        would train on the empty buffer's zero rows, and offspring are all GA."""
        return self.replay_rows >= self.config.learner.minibatch_size

    # ---- the budget ------------------------------------------------------------------------------

    def done(self) -> str | None:
        """Why the run stops now (a budget reached), or None."""
        return budget_reached(self.config, self.generation, self.evaluations, self.elapsed)

    # ---- a generation's row -----------------------------------------------------------------------

    def close_generation(self, columns: dict, seconds: float, phases: dict[str, float], busy_phase: str = "evaluate",
                         checkpoint: bool = True, archive: dict | None = None) -> dict:
        """Count generation `generation` (B evaluations) done after `seconds` of wall-clock and write its metrics
        row: the loop's `columns`, the phases' seconds, the counters, the archive's metrics (asked of the
        service, or `archive`: a device mirror's) and the env steps' rate (over `busy_phase`). With
        `checkpoint`, a checkpoint follows every `checkpoint.every` generations (its seconds are the row's
        `time_checkpoint`); a loop that checkpoints on its own passes False."""
        g = self.generation
        self.generation += 1
        self.evaluations += self.config.batch_size
        self.elapsed += seconds
        archive = self.archive.metrics() if archive is None else archive
        row = {**columns, M.GENERATION: g, M.EVALUATIONS: self.evaluations,
               **{k: archive[k] for k in M.ARCHIVE}, **{M.phase(p): s for p, s in phases.items()},
               M.TIME_GENERATION: seconds, M.TIME: self.elapsed}
        if M.ENV_STEPS in row and M.ENV_STEPS_PER_S not in row:
            row[M.ENV_STEPS_PER_S] = M.rate(row[M.ENV_STEPS], phases.get(busy_phase, 0.0))
        self.last_row = row  # a checkpoint carries it: a run stopped before its row is written keeps it
        if checkpoint and self.checkpoint_due():
            start = time.perf_counter()
            self.checkpoint()
            spent = time.perf_counter() - start
            self.elapsed += spent
            row.update({M.phase("checkpoint"): spent, M.TIME_GENERATION: seconds + spent, M.TIME: self.elapsed})
        self.run.append_row(row)
        self.on_generation(row)
        return row

    # ---- checkpoints -------------------------------------------------------------------------------

    def checkpoint_due(self, generations: int | None = None) -> bool:
        """Whether a checkpoint is due once `generations` (by default those closed) are done: every
        `checkpoint.every` generations, and also once `checkpoint.every_seconds` have passed since the last
        checkpoint started."""
        c = self.config.checkpoint
        return (self.generation if generations is None else generations) % c.every == 0 or (
            c.every_seconds > 0 and time.monotonic() - self._last_checkpoint >= c.every_seconds)

    def checkpoint(self) -> None:
        """Counters, the learner's networks, optimizers and key, and its replay's rows added since the checkpoint
        before (none twice for one generation)."""
        if self.checkpointed != self.generation:
            self.write_checkpoint(*self.start_checkpoint())

    def start_checkpoint(self) -> tuple[dict, ray.ObjectRef | Callable[[], dict] | None]:
        """A checkpoint of now, the learner's part still on its way: the counters and an object ref to the
        learner's `state()` (it runs after the learner calls sent before it), or the loop's `learner_part`.
        `write_checkpoint` saves it."""
        self._last_checkpoint = time.monotonic()
        # the replay's rows since the last checkpoint, of which it holds the last `replay_capacity`
        new_rows = min(self.transitions - self.transitions_saved, self.config.learner.replay_capacity)
        self.transitions_saved = self.transitions
        self.checkpointed = self.generation
        checkpoint = {"generation": self.generation, "evaluations": self.evaluations, "elapsed": self.elapsed,
                      "run_id": self.run_id, "time": time.time(), "row": self.last_row, "loop": self.checkpoint_extra(),
                      "transitions": self.transitions, "replay_capacity": self.config.learner.replay_capacity}
        if self.learner_part is not None:
            return checkpoint, self.learner_part(new_rows)
        if self.learner is None:
            return checkpoint, None
        return checkpoint, self.learner.state.remote(replay_rows=new_rows)

    def write_checkpoint(self, checkpoint: dict, learner_state: ray.ObjectRef | Callable[[], dict] | None) -> None:
        replay_rows = None
        if learner_state is not None:
            saved = ray.get(learner_state) if isinstance(learner_state, ray.ObjectRef) else learner_state()
            if saved.get("transitions_added", checkpoint["transitions"]) != checkpoint["transitions"]:
                raise RuntimeError(f"the learner holds {saved['transitions_added']:,} transitions, the run counted "
                                   f"{checkpoint['transitions']:,}: a learner call was lost")
            kept = {k: v for k, v in saved.items() if k not in ("transitions_added", "replay_rows")}  # a trainer's step
            checkpoint["learner"] = {**kept, "state": jax.tree.leaves(saved["state"]._replace(replay=None))}
            replay_rows = saved["replay_rows"]
        if checkpoint["generation"] % self.config.checkpoint.archive_snapshot_every == 0:
            self.archive.snapshot()
        self.run.save_checkpoint(checkpoint, replay_rows)
        faults.point("checkpointed", checkpoint["generation"])
        self.on_checkpoint(checkpoint["generation"])

    def restore(self) -> int:
        """Continue from the last checkpoint (if any); returns the generation it resumes at. The metrics files
        are made to agree with it: rows past it are dropped (those generations run again), and the row of its
        last generation, if the run stopped before writing it, is written from the checkpoint's copy."""
        checkpoint, replay = self.restored = self.run.load_checkpoint()
        rows = [r for r in self.run.rows() if checkpoint and r[M.GENERATION] < checkpoint["generation"]]
        if checkpoint and checkpoint.get("row") and (not rows or rows[-1][M.GENERATION] < checkpoint["generation"] - 1):
            rows.append(checkpoint["row"])
        self.run.write_rows(rows)
        if checkpoint is None:
            return 0
        self.generation, self.evaluations = checkpoint["generation"], checkpoint["evaluations"]
        self.elapsed, self.checkpointed = checkpoint["elapsed"], checkpoint["generation"]
        self.transitions = self.transitions_saved = checkpoint.get("transitions", 0)
        self.last_row = rows[-1] if rows else None
        self.loop_state = checkpoint.get("loop") or {}
        self._restore_learner(checkpoint, replay)
        return self.generation

    def _restore_learner(self, checkpoint: dict, replay) -> None:
        if self.learner is None or "learner" not in checkpoint:
            return
        template = ray.get(self.learner.state.remote())
        state = saved_learner_state(checkpoint, replay, template["state"])
        ray.get(self.learner.restore.remote({**checkpoint["learner"], "state": state,
                                             "transitions_added": checkpoint.get("transitions", 0)}))

    def learner_lost(self, err: Exception) -> int:
        """The learner's process or node was lost (`err`): Ray restarts the actor fresh, and it is given the
        last checkpoint's state and replay. Returns the generations that checkpoint holds: the loop trains the
        learner again on those after it, so it is the learner it lost."""
        deadline = time.monotonic() + 300
        while True:  # calls fail while Ray restarts the actor
            try:
                ray.get(self.learner.where.remote())
                break
            except ray.exceptions.RayActorError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        checkpoint, replay = self.run.load_checkpoint()
        at = 0  # no checkpoint yet: the restarted learner starts afresh, as the run's did
        if checkpoint is not None and "learner" in checkpoint:
            at = checkpoint["generation"]
            self._restore_learner(checkpoint, replay)
        log.warning("the learner was lost at generation %d (%s); Ray restarted it with the checkpoint of generation "
                    "%d, and it is trained again on the %d generations since", self.generation, type(err).__name__, at,
                    self.generation - at)
        return at


@contextlib.contextmanager
def interrupts_between_generations():
    """SIGINT and SIGTERM noted while inside (the main thread's: elsewhere none arrive), then KeyboardInterrupt
    raised on the way out; yields a function that says whether one came. A loop runs its generations inside, so a
    stop lands between two (a generation half done would leave the learner ahead of the counters)."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    got: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: got.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield lambda: bool(got)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if got:
        raise KeyboardInterrupt


def saved_learner_state(checkpoint: dict, replay, template):
    """The learner state (host arrays) a checkpoint holds, in the structure of `template` (a `LearnerState`),
    with its `replay` (a `ReplayState`, `RunDirectory.load_checkpoint`'s), or `replay=None` where the run had
    added no transitions (the learner keeps its own, empty)."""
    treedef = jax.tree.structure(template._replace(replay=None))
    leaves = checkpoint["learner"]["state"]
    if treedef.num_leaves != len(leaves):
        raise ValueError(f"the checkpoint's learner state has {len(leaves)} arrays, this config's "
                         f"{treedef.num_leaves}: the config changed since the checkpoint")
    return jax.tree.unflatten(treedef, leaves)._replace(replay=replay)
