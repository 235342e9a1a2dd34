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
from processes import gacqd, kill_tree, wait_for_rows
from test_run import TINY, B, T

from archive_store.store import ArchiveStore
from services.common import config as cfg
from services.run.run_dir import RunDirectory
from services.run.session import execute


def test_resume_after_the_insert_of_the_generation_in_flight_had_landed(ray_session, tmp_path, caplog):
    """Killed between a generation's insert and its checkpoint: on resume generation 0 is re-run identically
    (its repeated insert is answered as the first one), a later one differently (it selects from an archive
    that already holds it): that insert is refused by its request id, and the archive keeps one per generation."""
    import shutil

    settings = [s for s in TINY if not s.startswith("budget.")] + ['archive.grid="10"', "budget.evaluations=0"]
    config = cfg.resolve("map-elites", settings + ["budget.generations=2"])
    run = RunDirectory(execute(config, str(tmp_path / "run"), quiet=True)["run_dir"])
    first = run.rows()
    shutil.copytree(run.checkpoints, tmp_path / "at-2")
    longer = cfg.resolve("map-elites", settings + ["budget.generations=3"])
    execute(longer, run.path, resume=True, quiet=True)  # generation 2 reaches the archive ...
    seq = ArchiveStore(run.archive).seq
    shutil.rmtree(run.checkpoints)
    shutil.copytree(tmp_path / "at-2", run.checkpoints)  # ... and its checkpoint is lost
    with caplog.at_level("WARNING", logger="gacqd.run"):
        summary = execute(longer, run.path, resume=True, quiet=True)
    rows = run.rows()
    assert [r["generation"] for r in rows] == [0, 1, 2] and summary["evaluations"] == 3 * B
    assert rows[:2] == first and "added_ga" not in rows[2] and rows[2]["offspring_ga"] == B
    assert "generation 2 had reached the archive before the interruption" in caplog.text
    store = ArchiveStore(run.archive)
    assert store.seq == seq == 3  # one insert per generation
    store.close()

    shutil.rmtree(run.checkpoints)  # no checkpoint at all: generation 0 again, the very same batch
    os.makedirs(run.checkpoints)
    again = execute(cfg.resolve("map-elites", settings + ["budget.generations=1"]), run.path, resume=True, quiet=True)
    assert again["evaluations"] == B and run.rows()[0]["added_init"] == first[0]["added_init"]
    assert ArchiveStore(run.archive).seq == 3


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


def test_killed_between_the_replay_buffer_and_the_checkpoint_the_older_buffer_is_restored(tmp_path, monkeypatch):
    """The replay buffer is written before its checkpoint: a kill between the two leaves a buffer newer than
    the checkpoint, which would hold the transitions of generations that run again. Resume takes the newest
    buffer at or before the checkpoint, and the next complete checkpoint removes the others."""
    import services.run.run_dir as run_dir
    from learner.replay import Batch, ReplayState

    run = RunDirectory(str(tmp_path / "run"))
    run.create(cfg.resolve("pga-me-td3", TINY))
    replay = {g: ReplayState(Batch(*[np.full((4, 2), g, np.float32)] * 5), g, g) for g in (2, 4)}
    run.save_checkpoint({"generation": 2}, replay[2])
    run.save_checkpoint({"generation": 3}, None)
    write = run_dir.atomic_write

    def killed_before_the_checkpoint(path, data):
        if path.endswith(run_dir.CHECKPOINT):
            raise KeyboardInterrupt  # as a kill: the replay file is on disk, the checkpoint is not
        write(path, data)

    monkeypatch.setattr(run_dir, "atomic_write", killed_before_the_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        run.save_checkpoint({"generation": 4}, replay[4])
    monkeypatch.undo()
    checkpoint, restored = run.load_checkpoint()
    assert checkpoint["generation"] == 3 and restored["generation"] == 2
    assert [int(np.asarray(x).flat[0]) for x in restored["leaves"]] == [2] * 7
    run.save_checkpoint({"generation": 4}, replay[4])
    assert run.load_checkpoint()[1]["generation"] == 4
    assert sorted(os.listdir(run.checkpoints)) == [run_dir.CHECKPOINT, "replay_buffer-4.msgpack"]


@pytest.mark.parametrize("preset, replay_every", [("pga-me-td3", None), ("pga-me-td3", 1), ("pga-me-crossq", 1)],
                         ids=["default", "replay-every-1", "crossq"])
def test_checkpoint_then_restore_brings_the_learner_back_bit_for_bit(ray_session, tmp_path, preset, replay_every):
    """`RunState.checkpoint` after two generations, `restore` into a fresh learner of another seed: the
    networks, optimizer states, RNG key and counters come back bit for bit (CrossQ's batch renormalization
    statistics too); the replay buffer (data, position, size) too where the checkpoint holds it, and otherwise
    (the default, replay_every = 0) the fresh learner keeps its own empty one."""
    import jax
    import ray

    from learner.service import start_learner
    from services.run.pipelines import PIPELINES
    from services.run.processes import Services
    from services.run.state import RunState
    from services.run.sync_loop import SyncLoop

    settings = TINY + ([f"checkpoint.replay_every={replay_every}"] if replay_every else [])
    config = cfg.resolve(preset, settings)
    assert config.checkpoint.replay_every == (replay_every or 0)
    run = RunDirectory(str(tmp_path / "run"))
    info = run.create(config)
    services = Services(config, run, PIPELINES["sync"])
    try:
        loop = SyncLoop(RunState(config, run, info, services.archive, services.learner), services.pool,
                        services.learner)
        loop.step()
        loop.step()  # each step ends with its checkpoint (checkpoint.every = 1)
        saved = ray.get(services.learner.state.remote())
        ray.kill(services.learner)  # as a resumed run's, the learner is a new process
        policy = services.pool.policy
        fresh = services.learner = start_learner(config.learner, policy.obs_size, policy.action_size, seed=99)
        empty_replay = ray.get(fresh.state.remote())["state"].replay
        again = RunState(config, run, info, services.archive, fresh)
        assert again.restore() == 2 and (again.generation, again.evaluations) == (2, 2 * B)
        restored = ray.get(fresh.state.remote())
        assert restored["transitions_added"] == saved["transitions_added"] == sum(r["env_steps"] for r in run.rows())
        expected = saved["state"] if replay_every else saved["state"]._replace(replay=empty_replay)
        assert int(saved["state"].replay.size) > 0 and int(saved["state"].replay.position) > 0
        assert jax.tree.structure(restored["state"]) == jax.tree.structure(expected)
        for a, b in zip(jax.tree.leaves(restored["state"]), jax.tree.leaves(expected)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    finally:
        services.close()


def test_kill_9_then_resume_loses_at_most_the_generation_in_flight(tmp_path):
    run_dir = str(tmp_path / "killed")
    generations = 6
    settings = [a for s in TINY + ["checkpoint.replay_every=2"] if not s.startswith("budget.") for a in ("--set", s)]
    command = gacqd("run", "--preset", "pga-me-td3", "--task", "ant_uni", "--generations", str(generations),
                     "--run-dir", run_dir, "--quiet", *settings)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(command, env=env, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    run = RunDirectory(run_dir)
    wait_for_rows(proc, run, 3)
    kill_tree(proc)  # the run's own processes (driver, Ray's, workers), by id
    before = run.rows()
    checkpoint_at = RunDirectory(run_dir).load_checkpoint()[0]["generation"]
    config_before = open(os.path.join(run_dir, "config.toml")).read()
    assert 3 <= len(before) < generations

    resumed = subprocess.run(gacqd("resume", run_dir, "--quiet"), env=env, capture_output=True, text=True,
                             timeout=600)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    after = run.rows()
    assert [r["generation"] for r in after] == list(range(generations))
    assert [r["evaluations"] for r in after] == [B * (g + 1) for g in range(generations)]  # none counted twice
    checkpoint = RunDirectory(run_dir).load_checkpoint()[0]
    assert checkpoint["generation"] == generations and checkpoint["evaluations"] == generations * B
    kept = [r for r in before if r["generation"] < len(before) - 1]  # at most the one in flight is redone
    assert after[:len(kept)] == kept
    saved = checkpoint_at // 2 * 2  # the replay buffer came back from its checkpoint (every 2 generations)
    restored = sum(r["env_steps"] for r in after[:saved])
    assert after[checkpoint_at]["replay_size"] == restored + after[checkpoint_at]["env_steps"]
    assert open(os.path.join(run_dir, "config.toml")).read() == config_before
    assert "resuming" in resumed.stderr and f"{generations} generations" in resumed.stdout
    assert (f"compiling the ant_uni rollout ({B} policies x {T} steps) and the learner's train() and vary(); "
            f"cached in {os.environ['GACQD_JAX_CACHE']}") in resumed.stderr and "compiled in" in resumed.stderr
    store = ArchiveStore(run.archive)
    assert store.seq <= generations  # at most one insert per generation (none when nothing could enter), none twice
    assert store.archive.num_elites == after[-1]["num_elites"]
    store.close()




def test_offspring_are_all_ga_until_the_learner_replay_holds_a_training_batch(ray_session, tmp_path):
    """PG variation and the greedy actor train on the replay: before it holds a training batch (a fresh run's
    first generation here, where B x T = 80 transitions < 100, and the first generations after a resume
    without a replay checkpoint) every offspring is GA, and from then on the batch is split as configured."""
    settings = [s for s in TINY if not s.startswith("budget.")] + ["learner.batch_size=100", "budget.evaluations=0"]
    run_dir = execute(cfg.resolve("pga-me-td3", settings + ["budget.generations=3"]), str(tmp_path / "run"),
                      quiet=True)["run_dir"]
    execute(cfg.resolve("pga-me-td3", settings + ["budget.generations=6"]), run_dir, resume=True, quiet=True)
    rows = RunDirectory(run_dir).rows()
    assert [r["generation"] for r in rows] == list(range(6))
    for lifetime in (rows[:3], rows[3:]):  # a learner's life: the first session's, then the resumed one's
        held = 0
        for row in lifetime:
            if row["generation"] > 0:
                varied = row.get("offspring_pg", 0) + row.get("offspring_actor", 0)
                assert (varied > 0) == (held >= 100) and row["offspring_ga"] == B - varied, (row["generation"], held)
            held += row["env_steps"]
    assert any(r.get("offspring_pg", 0) for r in rows[:3]) and any(r.get("offspring_pg", 0) for r in rows[3:])
