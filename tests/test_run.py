"""End to end on the CPU: every preset through real Ray, the real gRPC archive server and real MJX.

Tiny settings (T=10, B=8, small critics) keep each run to seconds once compiled. Stopping and resuming runs
are tried in test_resume.py.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest
from PIL import Image
from processes import gacqd, kill_tree
from sockets import assert_loopback_only, listening_sockets

from archive_store.archive import ORIGINS
from archive_store.store import ArchiveStore
from evaluators.task_specs import TASKS
from services.common import config as cfg
from services.common.arguments import CommandError
from services.run.compare import compare
from services.run.offspring import batch_split
from services.run.run_dir import RunDirectory, RunDirectoryError
from services.run.session import execute

B, T, GENERATIONS = 8, 10, 3
TINY = [f"task.episode_length={T}", f"batch_size={B}", "archive.cvt_cells=32", "learner.num_loops=3",
        "learner.pg_steps=3", "learner.replay_capacity=5000", "learner.minibatch_size=32",
        "learner.actor_critic.critic_hidden=[32, 32]",
        "single_policy.warmup_steps=5", f"budget.generations={GENERATIONS}", "budget.evaluations=0",
        "pipeline=sync"]  # the Ray path; the default on a machine of one device or none is tests/test_device.py's
# QDax's per-step reward offsets (its `reward_offset` of each task), written out here as the reference
QD_OFFSET_PER_STEP = {"ant_uni": 3.24, "halfcheetah_uni": 9.231, "humanoid_uni": 0.0, "walker2d_uni": 1.413,
                      "hopper_uni": 0.9}
# every preset on ant_uni, and the mission's other tasks (walker2d and hopper are held to their hand-computed
# steps in test_tasks.py, and to QDax's QD-score offsets below)
RUNS = [(preset, "ant_uni") for preset in cfg.preset_names()] + [
    ("pga-me-td3", task) for task in ("halfcheetah_uni", "humanoid_uni")]


def test_every_task_has_qdaxs_qd_score_offset():
    """The archive's QD-score counts an elite of fitness -offset x T as 0, offset QDax's per-step one."""
    assert {name: spec.reward_offset for name, spec in TASKS.items()} == QD_OFFSET_PER_STEP


class Runs(dict):
    """{(preset, task): (config, summary, rows)}, each run once for 3 generations when a test first asks for it:
    a test's time (what pytest-timeout bounds) then holds its own run, not every preset's."""

    def __init__(self, root):
        super().__init__()
        self.root = root

    def __missing__(self, key: tuple[str, str]):
        preset, task = key
        config = cfg.resolve(preset, TINY, task=task)
        summary = execute(config, str(self.root / f"{preset}_{task}"), quiet=True)
        self[key] = config, summary, RunDirectory(summary["run_dir"]).rows()
        return self[key]


@pytest.fixture(scope="module")
def runs(ray_session, tmp_path_factory):
    """Each (preset, task) of RUNS, run when first needed."""
    return Runs(tmp_path_factory.mktemp("runs"))


@pytest.mark.parametrize("preset,task", RUNS, ids=[f"{p}-{t}" for p, t in RUNS])
def test_preset_runs_and_writes_sane_metrics(runs, preset, task):
    config, summary, rows = runs[preset, task]
    assert [r["generation"] for r in rows] == list(range(GENERATIONS))
    assert [r["evaluations"] for r in rows] == [B * (g + 1) for g in range(GENERATIONS)]
    assert summary["evaluations"] == GENERATIONS * B
    assert summary["stopped_by"] == f"the generation budget ({GENERATIONS})"
    added = [sum(r.get(f"added_{o}", 0) for o in ORIGINS) for r in rows]
    single = config.mode == "single-policy"
    assert rows[0]["num_elites"] == added[0] >= 1  # into an empty archive every addition is a new elite
    for before, r, n in zip(rows, rows[1:], added[1:]):
        assert r["num_elites"] - before["num_elites"] <= n  # each new elite was counted as an addition
    for previous, r in zip([{"time": 0.0}] + rows, rows):
        parts = sum(v for k, v in r.items() if k.startswith("time_") and k != "time_generation")
        assert parts <= r["time_generation"] == pytest.approx(r["time"] - previous["time"], abs=0.05)
        assert r["env_steps_per_s"] == pytest.approx(r["env_steps"] / r["time_train" if single else "time_evaluate"])
    if single:  # the greedy actor, once per generation; B x T env steps of training
        assert all(r["offspring_actor"] == 1 and r["env_steps"] == B * T for r in rows)
        assert rows[-1]["replay_size"] == GENERATIONS * B * T
        critic_updates = B * T * config.single_policy.critic_updates_per_transition  # past the warm-up: all
        assert rows[-1]["learner_steps_per_s"] >= critic_updates / rows[-1]["time_train"]  # timed within train
    else:
        assert rows[0]["offspring_init"] == B
        split = batch_split(config).as_dict()
        assert {o: rows[1].get(f"offspring_{o}", 0) for o in split} == split and sum(split.values()) == B
        steps = [r["env_steps"] for r in rows]  # alive steps: all of them where the task never ends early
        assert all(B <= n <= B * T for n in steps) and (steps == [B * T] * GENERATIONS or TASKS[task].terminates)
        if config.needs_learner:  # every alive step of every offspring reached the replay buffer
            assert [r["replay_size"] for r in rows] == list(np.cumsum(steps))
    if config.needs_learner:
        assert np.isfinite(rows[-1]["critic_loss"]) and np.isfinite(rows[-1]["actor_loss"])
        assert ("alpha" in rows[-1]) == (config.learner.actor_critic.algorithm in ("sac", "droq"))
    else:
        assert "critic_loss" not in rows[-1] and "offspring_pg" not in rows[1]
    run = RunDirectory(summary["run_dir"])
    assert cfg.load_toml(os.path.join(run.path, "config.toml")) == config
    assert all(os.path.getsize(p) > 1000 for p in summary["plots"]) and len(summary["plots"]) == 4
    with open(run.metrics_csv) as f:
        assert len(f.read().strip().splitlines()) == GENERATIONS + 1
    store = ArchiveStore(run.archive)  # the embedded archive: durable, and what the last row says of it
    fitness = store.archive.fitness[store.archive.filled_cells].astype(np.float64)
    store.close()
    offset = QD_OFFSET_PER_STEP[task] * T  # QDax's: the QD-score counts an elite of fitness -offset as 0
    assert rows[-1]["num_elites"] == len(fitness) and rows[-1]["coverage"] == pytest.approx(100 * len(fitness) / 32)
    assert rows[-1]["qd_score"] == pytest.approx(np.sum(fitness + offset), rel=1e-9)
    assert (rows[-1]["max_fitness"], rows[-1]["mean_fitness"]) == pytest.approx((fitness.max(), fitness.mean()))
    with Image.open(os.path.join(run.plots, "archive.png")) as png:  # the picture shows every elite
        assert int(png.text["Elites"]) == rows[-1]["num_elites"]
        assert f"{rows[-1]['num_elites']} elites" in png.text["Title"]


@pytest.mark.parametrize("preset", ["pga-me-td3", "map-elites"])
def test_a_generation_is_one_insert_and_its_additions_are_counted_per_origin(runs, preset):
    """The archive saw at most one insert per generation (request id RUN:GENERATION) holding every origin (a
    generation whose offspring the client found all hopeless sends none, and adds nothing); the metrics'
    added_ORIGIN are that insert's additions by origin, each counted once: no cell is added twice in a
    generation, and the last generation's elites (none replaced since) are exactly those counts."""
    config, summary, rows = runs[preset, "ant_uni"]
    run_id = json.load(open(os.path.join(summary["run_dir"], "run.json")))["run_id"]
    store = ArchiveStore(os.path.join(summary["run_dir"], "archive"))
    requests, archive = dict(store.recent), store.archive
    store.close()
    ids = [f"{run_id}:{g}" for g in range(GENERATIONS)]
    assert list(requests) == [i for i in ids if i in requests] and ids[0] in requests and len(requests) >= 2
    elites = archive.filled_cells
    for g, row in enumerate(rows):
        counts = {o: row.get(f"added_{o}", 0) for o in ORIGINS}
        if ids[g] not in requests:
            assert sum(counts.values()) == 0
            continue
        result, _ = requests[ids[g]]  # the rows the client sent (it answers hopeless ones itself)
        added = result.ids >= 0
        assert sum(counts.values()) == int(np.sum(added)) == len(set(result.cells[added]))
        survivors = {o: int(np.sum((archive.generation[elites] == g) & (archive.origin[elites] == ORIGINS.index(o))))
                     for o in ORIGINS}
        if g == GENERATIONS - 1:
            assert survivors == counts
        else:
            assert all(survivors[o] <= counts[o] for o in ORIGINS)
    assert rows[-1]["offspring_ga"] + rows[-1].get("offspring_pg", 0) + rows[-1].get("offspring_actor", 0) == B


def test_compare_on_runs_from_the_tests(runs, tmp_path):
    """Three seeds of map-elites beside one run of each other preset: the medians and quartiles are numpy's
    of the runs' own last rows, and the rank-sum tests scipy's on them."""
    from scipy import stats

    seeds = [runs["map-elites", "ant_uni"][1]["run_dir"]] + [
        execute(cfg.resolve("map-elites", TINY + [f"seed={seed}"]), str(tmp_path / f"me{seed}"), quiet=True)["run_dir"]
        for seed in (1, 2)]
    finals = {"map-elites": [RunDirectory(d).rows()[-1]["qd_score"] for d in seeds]}
    others = {preset: runs[preset, task][1]["run_dir"] for preset, task in RUNS
              if task == "ant_uni" and preset != "map-elites"}
    finals.update({preset: [runs[preset, "ant_uni"][2][-1]["qd_score"]] for preset in others})
    result = compare(seeds + list(others.values()), str(tmp_path / "compare"))
    by_preset = {row["preset"]: row for row in result["summary"] if row["metric"] == "qd_score"}
    assert set(by_preset) == set(finals) and len(set(finals["map-elites"])) == 3
    for preset, values in finals.items():
        row = by_preset[preset]
        assert (row["n"], row["median"]) == (len(values), pytest.approx(np.median(values)))
        assert (row["q1"], row["q3"]) == pytest.approx(tuple(np.percentile(values, [25, 75])))
    assert by_preset["map-elites"]["seeds"] == [0, 1, 2]
    tests = [t for t in result["tests"] if t["metric"] == "qd_score"]
    n = len(finals)
    assert len(tests) == n * (n - 1) // 2
    for t in tests:
        expected = stats.ranksums(finals[t["a"]], finals[t["b"]])
        assert (t["statistic"], t["p"]) == pytest.approx((expected.statistic, expected.pvalue))
        assert t["p_bonferroni"] == pytest.approx(min(1.0, expected.pvalue * len(tests)))
    assert all(open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n" for p in result["plots"])
    assert os.path.exists(tmp_path / "compare" / "compare.json")


@pytest.mark.parametrize("preset", ["pga-me-td3", "pga-me-sac", "sac"])
def test_playback_of_the_best_elite_of_a_run_gives_its_stored_fitness_and_descriptor(runs, capsys, preset):
    """A run records each elite's key and slot: its playback is its evaluation again, bit for bit
    (stochastic SAC policies included, and the single-policy actor evaluated alone)."""
    from archive_store.store import read_store
    from services.cli import main

    config, summary, rows = runs[preset, "ant_uni"]
    assert main(["playback", summary["run_dir"], "--best", "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    archive, _, _ = read_store(os.path.join(summary["run_dir"], "archive"))
    best = archive.filled_cells[np.argmax(archive.fitness[archive.filled_cells])]
    assert replayed["exact"] and replayed["stochastic"] == config.stochastic_evaluation
    assert replayed["return"] == archive.fitness[best] == pytest.approx(rows[-1]["max_fitness"])
    assert replayed["descriptor"] == archive.descriptors[best].tolist()


def test_a_genotype_evaluated_in_two_generations_of_a_td3_run_scores_the_same(runs):
    """The paper's start state: every evaluation of a run starts from one state drawn from its seed (the
    archive records its key), so an elite of generation 0 evaluated again under the key and in the slot of an
    elite of generation 1 gives its stored fitness and descriptor, to float rounding."""
    from archive_store.store import read_store
    from services.run import playback

    config, summary, _ = runs["pga-me-td3", "ant_uni"]
    archive, info, _ = read_store(os.path.join(summary["run_dir"], "archive"))
    assert info["start_key"] == list(config.start_key)
    filled = archive.filled_cells
    first, later = filled[archive.generation[filled] == 0][0], filled[archive.generation[filled] >= 1][0]
    elite = playback.find_elite(summary["run_dir"], cell=int(first))
    other = playback.find_elite(summary["run_dir"], cell=int(later))
    assert not np.array_equal(elite.eval_key, other.eval_key) and elite.eval_slot != other.eval_slot
    again = playback.play(dataclasses.replace(elite, eval_key=other.eval_key, eval_slot=other.eval_slot))
    assert again["return"] == pytest.approx(elite.fitness, rel=1e-4, abs=1e-4)
    np.testing.assert_allclose(again["descriptor"], elite.descriptor, atol=1e-6)
    assert dataclasses.replace(config, seed=1).start_key != config.start_key
    assert cfg.resolve("pga-me-td3", ["task.start=random"]).start_key is None  # a fresh start per evaluation


def test_sync_runs_are_reproducible_for_a_seed(runs):
    """pga-me-original and pga-me-td3 differ only in G (which TINY sets) and their names: two runs of one config
    and seed."""
    (config, _, first), (other, _, again) = runs["pga-me-td3", "ant_uni"], runs["pga-me-original", "ant_uni"]
    assert config != other
    assert dataclasses.replace(other, preset=config.preset, description=config.description) == config
    for key in ("qd_score", "coverage", "max_fitness", "added_ga", "added_pg", "critic_loss"):
        assert [r.get(key, 0) for r in again] == pytest.approx([r.get(key, 0) for r in first], rel=1e-5), key


@pytest.mark.parametrize("preset", ["pga-me-td3", "sac"])
def test_profile_adds_up_the_phases_of_the_metrics_rows(runs, capsys, preset, tmp_path):
    from services.cli import main

    _, summary, rows = runs[preset, "ant_uni"]
    assert main(["profile", summary["run_dir"], "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    total = sum(r["time_generation"] for r in rows)
    assert result["seconds"] == pytest.approx(total) and result["evaluations"] == rows[-1]["evaluations"]
    phases = result["phases"]
    busy = "train" if preset == "sac" else "evaluate"
    assert phases[busy]["seconds"] == pytest.approx(sum(r[f"time_{busy}"] for r in rows))
    assert phases[busy]["median_per_generation"] == pytest.approx(np.median([r[f"time_{busy}"] for r in rows]))
    assert sum(p["seconds"] for p in phases.values()) == pytest.approx(total)
    assert result["idle_share"]["evaluators"] == pytest.approx(1 - phases["evaluate"]["share"])
    assert main(["profile", summary["run_dir"]]) == 0
    assert f"sync: {GENERATIONS} generations, {GENERATIONS * B} evaluations" in capsys.readouterr().out
    assert main(["profile", str(tmp_path)]) == 2 and "not a run directory" in capsys.readouterr().err


def test_a_run_dir_holding_a_run_or_other_files_is_refused(runs, tmp_path):
    config, summary, _ = runs["map-elites", "ant_uni"]
    with pytest.raises(RunDirectoryError, match="already holds a run: resume it with `gacqd resume"):
        execute(config, summary["run_dir"], quiet=True)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("a user's file")
    with pytest.raises(RunDirectoryError, match="is not empty and holds no run"):
        execute(config, str(mine), quiet=True)
    assert os.listdir(mine) == ["notes.txt"]


def test_run_against_a_remote_archive_service(runs, tmp_path):
    from archive_store.tessellation import CVT
    from services.archive.server import ArchiveServer
    from services.archive.stores import create_store

    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"  # over TLS, as `gacqd run --archive --tls-ca` does
    subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "1", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"], check=True, capture_output=True)
    config = cfg.resolve("map-elites", TINY)
    store = create_store(str(tmp_path / "served"), "ant_uni", CVT(32, 4, seed=0), T, config.policy_spec.to_dict(),
                         start_key=config.start_key)
    server = ArchiveServer(store, token="secret", tls=(cert.read_bytes(), key.read_bytes()))
    try:
        with pytest.raises(CommandError, match="no archive service answers"):  # a plaintext client: refused at once
            execute(config, str(tmp_path / "plain"), archive=server.address, token="secret", quiet=True)
        summary = execute(config, str(tmp_path / "run"), archive=server.address, token="secret", tls=str(cert),
                          quiet=True)
        assert store.archive.num_elites == RunDirectory(summary["run_dir"]).rows()[-1]["num_elites"] > 0
        assert not os.path.exists(os.path.join(summary["run_dir"], "archive"))  # nothing embedded
        sac = cfg.resolve("pga-me-sac", TINY)  # Gaussian-head policies: not this archive's
        with pytest.raises(CommandError, match="holds policy="):
            execute(sac, str(tmp_path / "mismatch"), archive=server.address, token="secret", tls=str(cert), quiet=True)
        assert not os.path.exists(tmp_path / "mismatch")  # a run that failed to start leaves no run directory
        with pytest.raises(CommandError, match="holds start_key="):  # another seed: another start state
            execute(cfg.resolve("map-elites", TINY + ["seed=1"]), str(tmp_path / "seed1"), archive=server.address,
                    token="secret", tls=str(cert), quiet=True)
    finally:
        server.stop()


def test_archive_serve_makes_the_archive_a_preset_needs(runs, tmp_path):
    """`gacqd archive serve --preset pga-me-sac`: Gaussian-head [64, 64] policies evaluated stochastically,
    so a SAC run can use it and a TD3 run is refused."""
    settings = [a for s in TINY for a in ("--set", s)]
    proc = subprocess.Popen(gacqd("archive", "serve", "--preset", "pga-me-sac", "--dir", str(tmp_path / "served"),
                                   "--port", "0", "--token", "secret", *settings),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("listening "), proc.stderr.read()
        address = line.split()[1]
        sac = cfg.resolve("pga-me-sac", TINY)
        summary = execute(sac, str(tmp_path / "sac"), archive=address, token="secret", quiet=True)
        assert summary["evaluations"] == GENERATIONS * B and summary["coverage"] > 0
        with pytest.raises(CommandError, match="holds policy="):
            execute(cfg.resolve("pga-me-td3", TINY), str(tmp_path / "td3"), archive=address, token="secret", quiet=True)
        with pytest.raises(CommandError, match="holds stochastic=True, this run needs False"):
            execute(cfg.resolve("pga-me-sac", TINY + ["evaluation.stochastic=false"]), str(tmp_path / "mean"),
                    archive=address, token="secret", quiet=True)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0


def _start_ray_head(attempts: int = 3) -> tuple[subprocess.Popen, int]:
    """A loopback Ray head (`ray start --head --block`) on a free port, returned once its GCS server and raylet
    listen. The port is free when chosen but may be taken before Ray binds it: then the head exits, and
    another port is tried."""
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    ray_cli = os.path.join(os.path.dirname(sys.executable), "ray")
    for _ in range(attempts):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        head = subprocess.Popen([ray_cli, "start", "--head", "--block", f"--port={port}", "--node-ip-address=127.0.0.1",
                                 "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats"],
                                env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 120
        while head.poll() is None and time.monotonic() < deadline:
            names = {listener.name for listener in listening_sockets(psutil.Process(head.pid))}
            if any("gcs_server" in n for n in names) and any("raylet" in n for n in names):
                return head, port
            time.sleep(0.1)
        kill_tree(head)
    raise AssertionError(f"no Ray head came up in {attempts} attempts")


def test_run_joins_a_ray_cluster_by_address(tmp_path):
    """`gacqd run --address` on a Ray head this test starts (loopback only) and stops by its process ids."""
    head, port = _start_ray_head()
    try:
        settings = [a for s in TINY if not s.startswith("budget.") for a in ("--set", s)]
        result = subprocess.run(gacqd("run", "--preset", "pga-me-td3", "--generations", "2", "--address",
                                       f"127.0.0.1:{port}", "--run-dir", str(tmp_path / "run"), "--quiet", *settings),
                                capture_output=True, text=True, timeout=600)  # joins loopback by itself
        assert result.returncode == 0, result.stdout + result.stderr
        assert [r["evaluations"] for r in RunDirectory(str(tmp_path / "run")).rows()] == [B, 2 * B]
        names = assert_loopback_only(psutil.Process(head.pid))
        assert any("gcs_server" in n for n in names), names
    finally:
        kill_tree(head)


def test_resume_refuses_a_directory_without_a_run(tmp_path):
    result = subprocess.run(gacqd("resume", str(tmp_path)), capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "not a run directory" in result.stderr


def test_run_cli_lists_presets_and_rejects_bad_overrides():
    listed = subprocess.run(gacqd("run", "--list-presets"), capture_output=True, text=True, timeout=120)
    assert listed.returncode == 0
    assert [line.split()[0] for line in listed.stdout.splitlines()] == cfg.preset_names()
    shown = subprocess.run(gacqd("run", "--preset", "pga-me-sac", "--set", "task.episode_length=10", "--set",
                                  "batch_size=8", "--show-config"), capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0
    parsed = cfg.from_dict(cfg.RunConfig, __import__("tomllib").loads(shown.stdout))
    assert (parsed.task.episode_length, parsed.batch_size, parsed.learner.actor_critic.algorithm) == (10, 8, "sac")
    bad = subprocess.run(gacqd("run", "--preset", "pga-me-td3", "--set", "learner.critic_stepz=3"),
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "unknown key 'learner.critic_stepz'" in bad.stderr
