"""The `device` pipeline (each generation one program on the device): real MJX, the archive server on loopback.

For the same seed it makes sync's offspring and gets sync's results; its program holds no conditional or while
loop; its loop reads only its reports under `jax.transfer_guard("disallow")`; its mirror ends as the archive
service's elites. Stopped and resumed, it ends as if undisturbed: tests/test_exact_resume.py.
"""

from __future__ import annotations

import functools
import json
import threading

import jax.numpy as jnp
import numpy as np
import pytest

from archive_store.store import ArchiveStore
from evaluators.generation import generation
from learner.runtime import transfers
from services.common import config as cfg
from services.run import device_loop
from services.run.run_dir import RunDirectory
from services.run.session import execute

# hopper: random policies fall at different steps, and its episodes are calm enough that programs compiled
# otherwise (the workers' rollout, the one program's) round them alike; ant's contacts amplify float rounding
# within 20 steps on this CPU
B, T, GENERATIONS = 8, 20, 4
# G = 3 loops per 4 evaluations (`learner.loops_batch`): 6 a generation, in both pipelines
SETTINGS = ["task.name=hopper_uni", f"task.episode_length={T}", f"batch_size={B}", "archive.cvt_cells=32",
            "learner.num_loops=3", "learner.loops_batch=4", "learner.pg_steps=3", "learner.replay_capacity=20000",
            "learner.minibatch_size=32",
            "learner.actor_critic.critic_hidden=[32, 32]", "checkpoint.archive_snapshot_every=1000",
            "budget.evaluations=0"]


def _config(preset: str, pipeline: str) -> cfg.RunConfig:
    return cfg.resolve(preset, [*SETTINGS, f"pipeline={pipeline}", f"budget.generations={GENERATIONS}"])


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    """preset -> the same config and seed run by sync and by device (made when first asked for); of the device
    run, its loop (after the run), each program call's transfer guard and the host reads of its main thread."""
    root, made = tmp_path_factory.mktemp("device"), {}

    def pair(preset: str):
        if preset not in made:
            made[preset] = _pair(preset, root / preset)
        return made[preset]

    return pair


@pytest.fixture(scope="module")
def runs(pairs):
    return pairs("pga-me-td3")


def _pair(preset: str, root):
    sync = RunDirectory(execute(_config(preset, "sync"), str(root / "sync"), quiet=True)["run_dir"])
    seen = {"loop": None, "guards": [], "reads": 0, "generations": 0}
    compile_, to_host = device_loop.DeviceLoop.compile, transfers.to_host

    def compile_and_watch(self):
        seconds = compile_(self)
        program, seen["loop"] = self.program, self

        def watched(state):
            try:  # an implicit transfer is refused under the loop's guard
                jnp.asarray(np.zeros(1, np.float32))
                seen["guards"].append("allowed")
            except Exception:  # noqa: BLE001 -- JAX raises its runtime error
                seen["guards"].append("disallowed")
            seen["generations"] += 1
            return program(state)

        self.program = watched
        return seconds

    def counted(tree):
        if threading.current_thread() is threading.main_thread():
            seen["reads"] += 1
        return to_host(tree)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(device_loop.DeviceLoop, "compile", compile_and_watch)
        patch.setattr(transfers, "to_host", counted)
        device = RunDirectory(execute(_config(preset, "device"), str(root / "device"), quiet=True)["run_dir"])
    return sync, device, seen


def _archive(run: RunDirectory) -> dict:
    store = ArchiveStore(run.archive)
    try:
        archive = store.archive
        cells = archive.filled_cells
        return {"cells": cells, "ids": archive.ids[cells], "fitness": archive.fitness[cells],
                "descriptors": archive.descriptors[cells], "genotypes": archive.genotypes[cells],
                "origin": archive.origin[cells], "requests": list(store.recent), "seq": store.seq}
    finally:
        store.close()


@pytest.mark.parametrize("preset", ["pga-me-td3", "pga-me-sac", "map-elites"])
def test_the_one_program_generation_gives_syncs_results_for_the_same_seed(pairs, preset):
    """TD3 (a deterministic head), SAC (sampled actions, the entropy's alpha) and MAP-Elites (no learner)."""
    sync, device, _ = pairs(preset)
    expected, got = sync.rows(), device.rows()
    assert [r["generation"] for r in got] == list(range(GENERATIONS))
    learned = ("critic_loss", "actor_loss", "alpha") if preset != "map-elites" else ()
    for want, row in zip(expected, got):
        counts = {k: v for k, v in want.items() if k.startswith(("offspring_", "added_"))}
        assert {k: row.get(k) for k in counts} == counts, row["generation"]
        for key in ("qd_score", "max_fitness", *(k for k in learned if k in want)):
            assert row[key] == pytest.approx(want[key], rel=1e-4), (row["generation"], key)
        assert (row["num_elites"], row["env_steps"], row.get("replay_size")) == (
            want["num_elites"], want["env_steps"], want.get("replay_size"))
    a, b = _archive(sync), _archive(device)
    np.testing.assert_array_equal(b["cells"], a["cells"])
    np.testing.assert_array_equal(b["ids"], a["ids"])
    np.testing.assert_array_equal(b["origin"], a["origin"])
    for field in ("fitness", "descriptors", "genotypes"):
        np.testing.assert_allclose(b[field], a[field], rtol=1e-4, atol=1e-4, err_msg=field)


def test_the_mirror_ends_as_the_archive_services_elites(runs):
    _, device, seen = runs
    mirror, archive = seen["loop"].mirror_rows(), _archive(device)
    np.testing.assert_array_equal(mirror["cells"], archive["cells"])
    for field in ("ids", "fitness", "descriptors", "genotypes", "origin"):
        np.testing.assert_array_equal(mirror[field], archive[field], err_msg=field)
    run_id = device.open()[1]["run_id"]
    assert set(archive["requests"]) <= {f"{run_id}:{g}" for g in range(GENERATIONS)}  # one insert a generation


def test_the_generations_program_holds_no_predicate_read(runs):
    loop = runs[2]["loop"]
    counts = transfers.program_counts(functools.partial(generation, loop.spec), loop.device)
    assert counts["predicate_reads"] == 0 and counts["ops"] > 0


def test_the_loop_reads_only_its_reports_under_the_transfer_guard(runs):
    _, device, seen = runs
    assert seen["generations"] == GENERATIONS and seen["guards"] == ["disallowed"] * GENERATIONS
    added = sum(1 for r in device.rows() if any(r.get(f"added_{o}") for o in ("init", "ga", "pg", "actor")))
    assert seen["reads"] == GENERATIONS + added  # the report, then the genotypes its mirror took
    with open(device.transfers) as f:
        moved = json.load(f)["sessions"][-1]
    driver = next(p for p in moved["processes"] if p["process"] == "driver")
    assert driver["from_process"] == 0 and len(moved["processes"]) == 1  # one process: nothing between processes
