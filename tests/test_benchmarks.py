"""The multi-configuration benchmarks: each configuration in a process of its own (JAX picks its backend once
per process), its record naming the devices and backend it computed on, and a GPU job's refusal of a run that
computed elsewhere."""

from __future__ import annotations

import json
import os

from benchmarks import time_to_quality

TINY = ["--tasks", "hopper_uni", "--G", "3", "--batch-size", "8", "--episode-length", "10", "--marks", "60",
        "--evaluations", "16", "--evaluation-marks", "8", "--set", "archive.cvt_cells=32", "learner.pg_steps=3",
        "learner.minibatch_size=32", "learner.replay_capacity=5000", "learner.actor_critic.critic_hidden=[32, 32]"]


def test_each_configuration_runs_in_its_own_process_and_names_its_backend(tmp_path):
    out = tmp_path / "records.json"
    assert time_to_quality.main([*TINY, "--configs", "device:8", "sync:8", "--runs", str(tmp_path / "runs"),
                                 "--out", str(out)]) == 0
    records = json.loads(out.read_text())
    assert [r["pipeline"] for r in records] == ["device", "sync"]
    pids = {r["pid"] for r in records}
    assert len(pids) == 2 and os.getpid() not in pids
    for r in records:
        assert r["backend"] == "cpu" and r["devices"]["driver"] == ["cpu:0 (cpu)"], r["devices"]
    assert records[1]["devices"]["evaluators"] == ["cpu:0 (cpu)"]  # sync's evaluators: its Ray workers'


def test_a_run_on_another_backend_than_required_is_refused(tmp_path):
    out = tmp_path / "records.json"
    assert time_to_quality.main([*TINY, "--configs", "device:8", "--require-backend", "gpu", "--runs",
                                 str(tmp_path / "runs"), "--out", str(out)]) == 1
    assert not out.exists()
