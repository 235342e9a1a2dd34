"""A disturbed run ends as the undisturbed one, bit for bit: killed with SIGKILL at a chosen instant (a fault-injection
point, `learner.runtime.faults`) or at any time, or stopped with SIGTERM, then resumed with `gacqd resume`; or with its
learner's process or an evaluator worker's killed mid-run. Its metrics rows (all but the seconds) and its final archive
(cells, ids, genotypes, fitness, descriptors, origins, inserts applied) equal the undisturbed run's, for both
pipelines. Every run is a `gacqd` process of its own, as a user's.
"""

from __future__ import annotations

import os
import signal
import subprocess

import numpy as np
import pytest
from processes import UNBUFFERED, gacqd, resume, run_then_kill, wait_for_rows

from archive_store.store import ArchiveStore
from learner.runtime.faults import KILL_AT_ENV, KILL_ONCE_ENV
from services.run.run_dir import RunDirectory

GENERATIONS = 6
# checkpoint.every = 2: a kill can land generations after the last checkpoint, one of them already in the archive
COMMON = ["learner.num_loops=3", "learner.pg_steps=3", "learner.minibatch_size=32",
          "learner.actor_critic.critic_hidden=[32, 32]", "archive.cvt_cells=32", "checkpoint.every=2",
          "budget.evaluations=0"]
# replays that wrap around: sync's of 200 rows takes up to 80 a generation, device's of 100 up to 160 (a checkpoint
# saves its last 100)
SETTINGS = {"sync": ["pipeline=sync", "task.name=ant_uni", "task.episode_length=10", "batch_size=8",
                     "learner.replay_capacity=200", *COMMON],
            # test_device.py's task: the one program's rollout on hopper
            "device": ["pipeline=device", "task.name=hopper_uni", "task.episode_length=20", "batch_size=8",
                       "learner.replay_capacity=100", *COMMON]}


def _args(pipeline: str) -> list[str]:
    return ["--preset", "pga-me-td3", "--generations", str(GENERATIONS),
            *[a for s in SETTINGS[pipeline] for a in ("--set", s)]]


def _run(run: RunDirectory, pipeline: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(gacqd("run", *_args(pipeline), "--run-dir", run.path, "--quiet"), capture_output=True,
                          text=True, env={**UNBUFFERED, **env}, timeout=600)


def _outcome(run: RunDirectory) -> tuple[list[dict], dict]:
    """The run's rows without their seconds and rates, and its archive's elites and inserts applied."""
    rows = [{k: v for k, v in r.items() if not (k == "time" or k.startswith("time_") or k.endswith("_per_s"))}
            for r in run.rows()]
    store = ArchiveStore(run.archive)
    try:
        a = store.archive
        cells = a.filled_cells
        archive = {"cells": cells, "ids": a.ids[cells], "genotypes": a.genotypes[cells], "fitness": a.fitness[cells],
                   "descriptors": a.descriptors[cells], "origin": a.origin[cells], "inserts": np.asarray(store.seq)}
    finally:
        store.close()
    return rows, archive


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory):
    """pipeline -> the undisturbed run's outcome (run when first asked for)."""
    root, made = tmp_path_factory.mktemp("undisturbed"), {}

    def outcome(pipeline: str):
        if pipeline not in made:
            run = RunDirectory(str(root / pipeline))
            done = _run(run, pipeline)
            assert done.returncode == 0, done.stderr[-3000:]
            made[pipeline] = _outcome(run)
        return made[pipeline]

    return outcome


def _assert_same(got: tuple[list[dict], dict], want: tuple[list[dict], dict]) -> None:
    rows, archive = got
    assert [r["generation"] for r in rows] == list(range(GENERATIONS))
    for row, expected in zip(rows, want[0]):
        assert row == expected, row["generation"]
    for field, values in want[1].items():
        np.testing.assert_array_equal(archive[field], values, err_msg=field)


@pytest.mark.parametrize("pipeline, kill", [
    ("sync", "inserted:3"),  # generation 3 in the archive, its learning and checkpoint (at 4) not done
    ("sync", "any-time"),
    ("sync", "sigterm"),  # noted, and the run stops at the end of the generation under way
    ("device", "inserted:3"),  # generation 3 posted to the archive, after the checkpoint that holds it
    ("device", "checkpointed:4"),  # the checkpoint of generation 3 written, its posts and row not done
    ("device", "any-time"),
    ("device", "sigterm"),
])
def test_killed_and_resumed_ends_as_the_undisturbed_run(undisturbed, tmp_path, pipeline, kill):
    run = RunDirectory(str(tmp_path / "run"))
    if kill == "any-time":
        assert len(run_then_kill(run, _args(pipeline), rows=3)) >= 3
        assert os.path.exists(run.archive_address) and run.live_archive_address() is None  # left stale, known so
    elif kill == "sigterm":
        proc = subprocess.Popen(gacqd("run", *_args(pipeline), "--run-dir", run.path, "--quiet"), env=UNBUFFERED,
                                start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        wait_for_rows(proc, run, 3)
        os.killpg(proc.pid, signal.SIGTERM)
        out, _ = proc.communicate(timeout=120)
        saved = run.load_checkpoint()[0]["generation"]
        assert proc.returncode == 130 and len(run.rows()) == saved >= 3, out
        assert f"interrupted: checkpoint of generation {saved} written" in out
    else:
        died = _run(run, pipeline, **{KILL_AT_ENV: kill})
        assert died.returncode == -signal.SIGKILL, died.stderr[-3000:]
    config = run.config_text()
    done = resume(run)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "resuming" in done.stderr and f"{GENERATIONS} generations" in done.stdout
    assert "Generation 0 is random" not in done.stderr  # what a resume's generations compute, from where it is
    assert run.config_text() == config and not os.path.exists(run.archive_address)
    _assert_same(_outcome(run), undisturbed(pipeline))


@pytest.mark.parametrize("kill", ["train:4", "rollout:3"], ids=["learner", "worker"])
def test_a_lost_learner_or_worker_leaves_the_undisturbed_run(undisturbed, tmp_path, kill):
    """The learner's process killed before its 4th train() (past the checkpoint at 2), or an evaluator worker's
    before its 3rd rollout: Ray restarts it, and the run goes on to the undisturbed run's end."""
    run = RunDirectory(str(tmp_path / "run"))
    done = _run(run, "sync", **{KILL_AT_ENV: kill, KILL_ONCE_ENV: str(tmp_path / "killed")})
    assert done.returncode == 0, done.stderr[-3000:]
    assert os.path.exists(tmp_path / "killed")  # the fault happened
    _assert_same(_outcome(run), undisturbed("sync"))
