"""The async pipeline end to end: real Ray, streaming workers, the learner, the archive server on loopback.

Every offspring made is inserted once, with the result of its own episode; its transitions reach the
learner once; a run killed with SIGKILL resumes without losing or double-counting evaluations.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import time

import jax
import numpy as np
import pytest
import ray
from processes import resume, run_then_kill

from archive_store.archive import ORIGINS
from archive_store.store import ArchiveStore
from evaluators.rollout import EvaluatorConfig, build_evaluator
from evaluators.stream_pool import StreamingPool
from services.archive.client import ArchiveClient
from services.common import config as cfg
from services.run.profile import profile
from services.run.run_dir import RunDirectory
from services.run.session import execute

# walker2d: random policies fall at different steps (slots are recycled), and its episodes are not chaotic
# enough over T steps for the streamed results to drift from the fixed rollout's beyond float rounding
B, T, BLOCKS, TASK = 16, 20, 16, "walker2d_uni"  # 256 evaluations
ASYNC = [f"task.name={TASK}", f"task.episode_length={T}", f"batch_size={B}", "archive.cvt_cells=32",
         "learner.num_loops=3",
         "learner.pg_steps=3", "learner.replay_capacity=20000", "learner.batch_size=32",
         "learner.actor_critic.critic_hidden=[32, 32]",
         "pipeline=async", "evaluation.slots=8", "evaluation.chunk_steps=5", "evaluation.chunks_per_poll=2",
         "checkpoint.archive_snapshot_every=1000", f"budget.generations={BLOCKS}", "budget.evaluations=0"]


@contextlib.contextmanager
def recording_inserts():
    """Every insert of the runs inside, recorded (the real calls go on unchanged)."""
    inserts = []
    insert = ArchiveClient.insert

    def recording_insert(self, genotypes, fitness, descriptors, origin="ga", metadata=None, request_id=None):
        inserts.append({"genotypes": np.array(genotypes), "fitness": np.array(fitness),
                        "descriptors": np.array(descriptors), "origins": np.array(origin),
                        "keys": np.array(metadata["eval_key"]), "request_id": request_id})
        return insert(self, genotypes, fitness, descriptors, origin, metadata, request_id)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ArchiveClient, "insert", recording_insert)
        yield inserts


@pytest.fixture(scope="module")
def recorded_run(ray_session, tmp_path_factory):
    """An async run of BLOCKS x B evaluations, with every insert and every submission to the pool recorded
    (the real calls go on unchanged)."""
    submitted = []
    submit = StreamingPool.submit

    def recording_submit(self, ids, genotypes, keys):
        submitted.append(np.array(genotypes))
        return submit(self, ids, genotypes, keys)

    config = cfg.resolve("pga-me-td3", ASYNC + ["checkpoint.replay_every=1"])
    with recording_inserts() as inserts, pytest.MonkeyPatch.context() as patch:
        patch.setattr(StreamingPool, "submit", recording_submit)
        summary = execute(config, str(tmp_path_factory.mktemp("async") / "run"), quiet=True)
    return config, summary, inserts, np.concatenate(submitted)


def test_every_offspring_is_inserted_once_with_its_own_episode(recorded_run):
    config, summary, inserts, submitted = recorded_run
    run = RunDirectory(summary["run_dir"])
    rows = run.rows()
    assert summary["stopped_by"] == f"the generation budget ({BLOCKS})" and summary["evaluations"] == BLOCKS * B
    assert [r["generation"] for r in rows] == list(range(BLOCKS))
    assert [r["evaluations"] for r in rows] == [B * (g + 1) for g in range(BLOCKS)]
    run_id = run.open()[1]["run_id"]
    assert [i["request_id"] for i in inserts] == [f"{run_id}:{g}" for g in range(BLOCKS)]  # one insert a block
    assert all(len(i["fitness"]) == B for i in inserts)
    inserted = np.concatenate([i["genotypes"] for i in inserts])
    # every genotype handed to the pool is inserted, and none twice (as multisets of rows: PG offspring of a
    # parent selected twice are the same genotype, as in QDax, but each is an episode of its own key)
    np.testing.assert_array_equal(inserted[np.lexsort(inserted.T)], submitted[np.lexsort(submitted.T)])
    assert len(np.unique(np.concatenate([i["keys"] for i in inserts]), axis=0)) == BLOCKS * B

    # each with the result of its own episode: the fixed rollout of that genotype under its key. Another
    # compiled program (a chunk of 8 slots) rounds differently, and contacts amplify it: most episodes agree
    # to ~1e-3, a few diverge further (a foot at the contact threshold, a fall one step later). A result
    # given to another episode misses by O(1), for nearly every row.
    evaluator = build_evaluator(EvaluatorConfig(TASK, T, config.policy_spec, start_key=config.start_key))
    lengths, fitness_ok, descriptors_ok = [], [], []
    for i, row in zip(inserts, rows):
        fixed, _ = jax.device_get(evaluator(i["genotypes"], i["keys"].astype(np.uint32)))
        fitness_ok += np.isclose(i["fitness"], fixed.fitness, rtol=1e-2, atol=1e-2).tolist()
        descriptors_ok += np.all(np.abs(i["descriptors"] - fixed.descriptors) <= 1 / T + 1e-6, axis=1).tolist()
        assert abs(row["env_steps"] - int(fixed.episode_lengths.sum())) <= 0.05 * row["env_steps"]
        lengths.append(fixed.episode_lengths)
        counts = {o: int(np.sum(i["origins"] == ORIGINS.index(o))) for o in ORIGINS}
        assert {o: row.get(f"offspring_{o}", 0) for o in ORIGINS} == counts
        assert sum(row["staleness_archive"]) == B - counts["init"]
        assert sum(row["staleness_learner"]) == counts["pg"] + counts["actor"]
    assert np.mean(fitness_ok) >= 0.95 and np.mean(descriptors_ok) >= 0.95, (np.mean(fitness_ok),
                                                                             np.mean(descriptors_ok))
    assert rows[0]["offspring_init"] == B and all("offspring_init" not in r for r in rows[1:])
    assert 1 < len(np.unique(np.concatenate(lengths))) and np.min(lengths) < T  # falls at several steps

    # the transitions of every step reached the learner once (no step of an unfinished episode is left)
    checkpoint, replay = run.load_checkpoint()
    assert checkpoint["generation"] == BLOCKS and replay["generation"] == BLOCKS
    assert int(replay["leaves"][-1]) == sum(r["env_steps"] for r in rows)  # the buffer's size


def test_the_profile_of_an_async_run_counts_its_staleness_and_occupancy(recorded_run):
    _, summary, _, _ = recorded_run
    rows = RunDirectory(summary["run_dir"]).rows()
    result = profile(rows, "async")
    archive = np.concatenate([np.repeat(np.arange(len(r["staleness_archive"])), r["staleness_archive"]) for r in rows])
    assert result["staleness"]["archive"] == {"p50": float(np.median(archive)), "max": float(archive.max())}
    assert archive.max() >= 1  # offspring were made while others were still evaluating
    slot_steps = sum(r["env_steps"] / r["slot_occupancy"] for r in rows)
    assert result["idle_share"]["evaluator_slots"] == pytest.approx(1 - sum(r["env_steps"] for r in rows) / slot_steps)
    assert 0 < result["idle_share"]["evaluator_slots"] < 1
    assert result["evaluations_per_s"] == pytest.approx(BLOCKS * B / sum(r["time_generation"] for r in rows))


def test_fresh_offspring_keep_their_archive_staleness_within_the_bound(ray_session, tmp_path):
    """With N slots and r = evaluation.in_flight_per_elite, a batch made from an archive of E elites is
    inserted at most min(floor(r x E / B), ceil(N / B)) blocks later (E at most the elites after the block
    before its own): a young archive is selected from fresh, and the offspring in flight grow with it."""
    b, slots, r = 8, 32, 0.75
    settings = [s for s in ASYNC if not s.startswith(("batch_size", "evaluation.slots", "budget.generations"))]
    config = cfg.resolve("map-elites", settings + [f"batch_size={b}", f"evaluation.slots={slots}",
                                                   f"evaluation.in_flight_per_elite={r}", "budget.generations=16"])
    rows = RunDirectory(execute(config, str(tmp_path / "run"), quiet=True)["run_dir"]).rows()
    elites = [0] + [row["num_elites"] for row in rows[:-1]]
    bounds = [min(math.floor(r * e / b), math.ceil(slots / b)) for e in elites]
    staleness = [len(row["staleness_archive"]) - 1 for row in rows]  # the largest value counted
    assert all(s <= bound for s, bound in zip(staleness, bounds)), list(zip(staleness, bounds))
    assert [row["staleness_max"] for row in rows] == [max(s, 0) for s in staleness]
    assert bounds[1] == 0 < max(bounds) and max(staleness) >= 1  # fresh at first, more in flight later


def test_kill_9_then_resume_loses_and_double_counts_no_evaluation(ray_session, tmp_path):
    run = RunDirectory(str(tmp_path / "killed"))
    settings = [a for s in ASYNC if not s.startswith("budget.") for a in ("--set", s)]
    before = run_then_kill(run, ["--preset", "pga-me-td3", "--generations", str(BLOCKS), *settings], 4)
    checkpoint_at = run.load_checkpoint()[0]["generation"]
    assert 4 <= len(before) < BLOCKS and checkpoint_at <= len(before)

    resumed = resume(run)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    after = run.rows()
    assert [r["generation"] for r in after] == list(range(BLOCKS))
    assert [r["evaluations"] for r in after] == [B * (g + 1) for g in range(BLOCKS)]
    assert after[:checkpoint_at] == before[:checkpoint_at]  # the rows up to the checkpoint are kept as they were
    checkpoint = run.load_checkpoint()[0]
    assert checkpoint["generation"] == BLOCKS and checkpoint["evaluations"] == BLOCKS * B
    run_id = run.open()[1]["run_id"]
    store = ArchiveStore(run.archive)  # its snapshot (written at the stop) remembers every request id it applied
    try:
        applied = {request_id: result for request_id, (result, _) in store.recent.items()}
        # one insert per block at most (a block that landed before the kill is refused when run again), each of
        # at most B evaluations, and no other insert
        assert store.seq == len(applied) and set(applied) <= {f"{run_id}:{g}" for g in range(BLOCKS)}
        assert all(len(result.status) <= B for result in applied.values())
        assert store.archive.num_elites == after[-1]["num_elites"]
    finally:
        store.close()


SETTINGS = [s for s in ASYNC if not s.startswith("budget.")] + ["budget.evaluations=0"]


def test_a_resumed_run_makes_its_next_batches_under_new_keys(ray_session, tmp_path, monkeypatch):
    """Batches are made ahead of the blocks that insert them, so at a stop some batches past the checkpoint's
    generation number exist, and some of their episodes may be inserted already. The resumed run goes on from
    the batch count in its checkpoint: no batch number (its selection seed, its GA noise, its evaluation keys)
    is used twice, and no evaluation key of an inserted episode comes again."""
    import services.run.async_loop as async_loop
    from services.run.state import RunState

    made, make = [], async_loop.make_offspring
    monkeypatch.setattr(async_loop, "make_offspring", lambda *args, **kw: made.append(args[3]) or make(*args, **kw))
    close = RunState.close_generation

    def interrupted_after_block_3(self, *args, **kw):  # as Ctrl-C there: the run checkpoints, then stops
        row = close(self, *args, **kw)
        if self.generation == 4 and not self.run.load_checkpoint()[0]:
            raise KeyboardInterrupt
        return row

    run_dir = str(tmp_path / "run")
    config = cfg.resolve("pga-me-td3", SETTINGS + ["budget.generations=8", "checkpoint.every=100",
                                                   "evaluation.in_flight_per_elite=100"])  # two batches at once
    with recording_inserts() as inserts:
        with monkeypatch.context() as interrupt, pytest.raises(KeyboardInterrupt):
            interrupt.setattr(RunState, "close_generation", interrupted_after_block_3)
            execute(config, run_dir, quiet=True)
        checkpoint = RunDirectory(run_dir).load_checkpoint()[0]
        first_session = len(made)
        assert checkpoint["generation"] == 4 and first_session > 4  # batches 4, ... made before the stop
        execute(config, run_dir, resume=True, quiet=True)
    assert len(set(made)) == len(made) and len(made) > first_session, made  # every batch number once
    assert [i["request_id"].split(":")[1] for i in inserts] == [str(g) for g in range(8)]
    keys = np.concatenate([i["keys"] for i in inserts])
    assert len(np.unique(keys, axis=0)) == len(keys) == 8 * B


def test_checkpoints_are_written_off_the_loop_thread(ray_session, tmp_path, monkeypatch):
    """A slow disk (each checkpoint write takes 0.4 s here) does not slow the blocks: the writes run on a
    thread of their own, in order, and the run's last checkpoint is complete."""
    write = RunDirectory.save_checkpoint

    def slow_write(self, checkpoint, replay_buffer=None):
        time.sleep(0.4)
        write(self, checkpoint, replay_buffer)

    monkeypatch.setattr(RunDirectory, "save_checkpoint", slow_write)
    blocks = 6
    summary = execute(cfg.resolve("pga-me-td3", SETTINGS + [f"budget.generations={blocks}"]), str(tmp_path / "run"),
                      quiet=True)
    run = RunDirectory(summary["run_dir"])
    rows = run.rows()
    assert sum(r["time_checkpoint"] for r in rows) < 0.2 * blocks * 0.4  # (on the loop thread: all of it)
    checkpoint = run.load_checkpoint()[0]
    assert checkpoint["generation"] == blocks and checkpoint["row"] == rows[-1]


def test_a_lost_learner_rewinds_the_train_calls_its_offspring_count_from(ray_session, tmp_path):
    """The learner restored after a loss holds the state of the last checkpoint: the offspring it makes next
    count their learner staleness from that checkpoint's train() calls, not from those sent before the loss,
    and (without a replay checkpoint) it varies nothing until its replay holds a training batch again."""
    from services.run.async_loop import AsyncLoop
    from services.run.pipelines import PIPELINES
    from services.run.processes import Services
    from services.run.state import RunState

    config = cfg.resolve("pga-me-td3", SETTINGS + ["budget.generations=3"])
    run = RunDirectory(execute(config, str(tmp_path / "run"), quiet=True)["run_dir"])
    services = Services(config, run, PIPELINES["async"])
    try:
        state = RunState(config, run, run.open()[1], services.archive, services.learner)
        assert state.restore() == 3
        loop = AsyncLoop(state, services.pool, services.learner)
        loop.trains_sent, state.replay_rows = 7, 10_000  # as after four more blocks, their train() calls sent
        # A call in flight when the learner dies: sent to a stopped process, which is then killed (Ray restarts
        # it, new and empty). A call made after the kill could instead wait for the restarted process.
        pid = ray.get(services.learner.where.remote())[0]
        os.kill(pid, signal.SIGSTOP)
        in_flight = services.learner.where.remote()
        assert not ray.wait([in_flight], timeout=1.0)[0]  # pushed to the stopped process, not answered
        os.kill(pid, signal.SIGKILL)
        assert loop._from_learner([in_flight]) is None  # seen lost, and restored
        assert loop.trains_sent == 3 and state.replay_rows == 0 and not state.replay_ready
    finally:
        services.close()
