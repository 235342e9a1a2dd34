"""Stopping and resuming a run: kill -9, SIGTERM and a kill in each window between a generation's writes
(its insert, checkpoint, replay buffer and metrics row); every resumed run ends with each generation once.

The kill -9 test runs `gacqd run` as its own process tree and resumes it with `gacqd resume`.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest
from processes import kill_tree
from test_run import TINY, B

from services.common import config as cfg
from services.run.run_dir import RunDirectory
from services.run.session import execute

# `gacqd run`, held in the window between a generation's checkpoint and its metrics row (argv: the run's).
HELD_BETWEEN_CHECKPOINT_AND_ROW = """
import os, sys, time
from services.run.run_dir import RunDirectory
append_row = RunDirectory.append_row
def held(self, row):
    if row["generation"] == 1:
        open(os.path.join(self.path, "held"), "w").close()
        time.sleep(3600)
    append_row(self, row)
RunDirectory.append_row = held
from services.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _resume_and_check_every_row(run_dir: str, generations: int) -> None:
    config = cfg.load_toml(os.path.join(run_dir, "config.toml"))
    execute(config, run_dir, resume=True, quiet=True)
    run = RunDirectory(run_dir)
    rows = run.rows()
    assert [r["generation"] for r in rows] == list(range(generations))
    assert [r["evaluations"] for r in rows] == [B * (g + 1) for g in range(generations)]
    with open(run.metrics_csv) as f:
        first_column = [line.split(",")[0] for line in f.read().splitlines()]
    assert first_column == ["generation"] + [str(g) for g in range(generations)]


def test_killed_between_the_checkpoint_and_the_metrics_row_the_row_is_kept(ray_session, tmp_path):
    """kill -9 after generation 1's checkpoint, before its row is written: resume starts at generation 2
    (the checkpoint's), and generation 1's row comes from the checkpoint, so no row is missing."""
    run_dir = str(tmp_path / "held")
    settings = [a for s in TINY if not s.startswith("budget.") for a in ("--set", s)]
    proc = subprocess.Popen([sys.executable, "-c", HELD_BETWEEN_CHECKPOINT_AND_ROW, "run", "--preset", "map-elites",
                             "--generations", "3", "--run-dir", run_dir, "--quiet", *settings],
                            start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 300
    while not os.path.exists(os.path.join(run_dir, "held")):
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < deadline, "the run never reached generation 1's metrics row"
        time.sleep(0.05)
    kill_tree(proc)
    run = RunDirectory(run_dir)
    assert [r["generation"] for r in run.rows()] == [0] and run.load_checkpoint()[0]["generation"] == 2
    _resume_and_check_every_row(run_dir, 3)


def test_sigterm_between_the_checkpoint_and_the_metrics_row_keeps_the_row(ray_session, tmp_path, monkeypatch):
    """SIGTERM (as Ctrl-C) in the same window: the interrupt's checkpoint carries the row too."""
    run_dir = str(tmp_path / "interrupted")
    append_row = RunDirectory.append_row

    def interrupted(self, row):
        if row["generation"] == 1:
            raise KeyboardInterrupt
        append_row(self, row)

    monkeypatch.setattr(RunDirectory, "append_row", interrupted)
    with pytest.raises(KeyboardInterrupt):
        execute(cfg.resolve("map-elites", TINY + ["budget.generations=3"]), run_dir, quiet=True)
    monkeypatch.undo()
    assert [r["generation"] for r in RunDirectory(run_dir).rows()] == [0]
    _resume_and_check_every_row(run_dir, 3)


def test_the_replay_saved_by_increments_comes_back_as_the_buffer_it_was(tmp_path, monkeypatch):
    """Checkpoints each save the rows a replay took since the one before (`newest_rows`); loading gives the very
    buffer (rows in their slots, position, size) at each, across wrap-arounds and an append larger than the
    capacity. A kill between a segment's write and its checkpoint leaves a segment the checkpoint does not hold:
    loading passes over it, and the next checkpoint removes it with those the buffer has overwritten."""
    import jax
    import jax.numpy as jnp

    import services.run.run_dir as run_dir
    from learner.replay import Batch, FIFOReplay, newest_rows

    capacity, rng = 10, np.random.default_rng(0)
    replay, state = FIFOReplay(capacity), FIFOReplay(capacity).init(2, 1)
    run = RunDirectory(str(tmp_path / "run"))
    run.create(cfg.resolve("pga-me-td3", TINY))
    total = saved = 0
    for generation, appended in enumerate([4, 0, 7, 3, 13, 2], 1):
        rows = Batch(*(jnp.asarray(rng.normal(size=(appended, *shape)), jnp.float32)
                       for shape in ((2,), (1,), (), (2,), ())))
        state = replay.add(state, rows, jnp.ones(appended, bool))
        total += appended
        new = min(total - saved, capacity)
        increment = jax.device_get(newest_rows(state, new)) if new else None
        checkpoint = {"generation": generation, "transitions": total, "replay_capacity": capacity}
        if generation == 5:  # killed in between: the segment is on disk, the checkpoint is not
            write = run_dir.atomic_write

            def killed_before_the_checkpoint(path, data, write=write):
                if path.endswith(run_dir.CHECKPOINT):
                    raise KeyboardInterrupt
                write(path, data)

            monkeypatch.setattr(run_dir, "atomic_write", killed_before_the_checkpoint)
            with pytest.raises(KeyboardInterrupt):
                run.save_checkpoint(checkpoint, increment)
            monkeypatch.undo()
            loaded, buffer = run.load_checkpoint()
            assert loaded["generation"] == 4 and int(buffer.position) == saved % capacity
            assert f"{run_dir.SEGMENT_PREFIX}{total - new:015d}.msgpack" in os.listdir(run.checkpoints)
        run.save_checkpoint(checkpoint, increment)
        saved = total
        loaded, buffer = run.load_checkpoint()
        assert loaded["generation"] == generation
        for a, b in zip(jax.tree.leaves(buffer), jax.tree.leaves(state)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        held = sorted(n for n in os.listdir(run.checkpoints) if n.startswith(run_dir.SEGMENT_PREFIX))
        firsts = [int(n[len(run_dir.SEGMENT_PREFIX):-len(".msgpack")]) for n in held]
        assert firsts[0] <= max(total - capacity, 0) and (len(firsts) < 2 or firsts[1] > total - capacity)


@pytest.mark.parametrize("preset", ["pga-me-td3", "pga-me-crossq"])
def test_checkpoint_then_restore_brings_the_learner_back_bit_for_bit(ray_session, tmp_path, preset):
    """`RunState.checkpoint` after two generations (each a checkpoint: its replay rows by increments), `restore`
    into a fresh learner of another seed: the networks, optimizer states, RNG key, counters and replay buffer
    (data, position, size) come back bit for bit (CrossQ's batch renormalization statistics too)."""
    import jax
    import ray

    from learner.service import start_learner
    from services.run.pipelines import PIPELINES
    from services.run.processes import Services
    from services.run.state import RunState
    from services.run.sync_loop import SyncLoop

    config = cfg.resolve(preset, TINY)
    run = RunDirectory(str(tmp_path / "run"))
    info = run.create(config)
    services = Services(config, run, PIPELINES["sync"])
    try:
        loop = SyncLoop(RunState(config, run, info, services.archive, services.learner), services.pool,
                        services.learner)
        loop.step()
        loop.step()  # each step ends with its checkpoint (checkpoint.every = 1)
        saved = ray.get(services.learner.state.remote())
        whole = ray.get(services.learner.state.remote(replay_rows=config.learner.replay_capacity))["replay_rows"]
        ray.kill(services.learner)  # as a resumed run's, the learner is a new process
        policy = services.pool.policy
        fresh = services.learner = start_learner(config.learner, policy.obs_size, policy.action_size, seed=99)
        again = RunState(config, run, info, services.archive, fresh)
        assert again.restore() == 2 and (again.generation, again.evaluations) == (2, 2 * B)
        restored = ray.get(fresh.state.remote())
        assert restored["transitions_added"] == saved["transitions_added"] == sum(r["env_steps"] for r in run.rows())
        held = int(saved["transitions_added"])
        assert 0 < held < config.learner.replay_capacity
        assert jax.tree.structure(restored["state"]) == jax.tree.structure(saved["state"])
        for a, b in zip(jax.tree.leaves(restored["state"]), jax.tree.leaves(saved["state"])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        again_whole = ray.get(fresh.state.remote(replay_rows=config.learner.replay_capacity))["replay_rows"]
        for a, b in zip(again_whole, whole):  # the ring, all of it, in its order (zeros past the rows added)
            np.testing.assert_array_equal(a, b)
    finally:
        services.close()


def test_offspring_are_all_ga_until_the_learner_replay_holds_a_training_batch(ray_session, tmp_path):
    """PG variation and the greedy actor train on the replay: before it holds a training batch (a fresh run's
    first generation here, where B x T = 80 transitions < 100) every offspring is GA, and from then on the batch is
    split as configured, a resumed run's first generation included (its replay comes back with the checkpoint).
    The run folder is made an older one's, whose config.toml names the minibatch `learner.batch_size`: it resumes
    with that value."""
    settings = [s for s in TINY if not s.startswith("budget.")] + ["learner.minibatch_size=100", "budget.evaluations=0"]
    run_dir = execute(cfg.resolve("pga-me-td3", settings + ["budget.generations=3"]), str(tmp_path / "run"),
                      quiet=True)["run_dir"]
    run = RunDirectory(run_dir)
    with open(run.config_file) as f:
        text = f.read()
    with open(run.config_file, "w") as f:
        f.write(text.replace("minibatch_size = 100", "batch_size = 100"))
    config, _ = run.open()
    assert config.learner.minibatch_size == 100
    execute(cfg.override(config, "budget.generations", "6"), run_dir, resume=True, quiet=True)
    rows = RunDirectory(run_dir).rows()
    assert [r["generation"] for r in rows] == list(range(6))
    held = 0
    for row in rows:
        if row["generation"] > 0:
            varied = row.get("offspring_pg", 0) + row.get("offspring_actor", 0)
            assert (varied > 0) == (held >= 100) and row["offspring_ga"] == B - varied, (row["generation"], held)
        held += row["env_steps"]
    assert rows[0].get("offspring_pg", 0) == 0 and rows[3].get("offspring_pg", 0) > 0
