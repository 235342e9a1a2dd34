"""`gacqd playback` on a tiny real archive of genuinely evaluated ant policies (T = 10): choosing the elite,
reproducing its stored fitness and descriptor, errors, a real gRPC archive service, the CLI, rendering."""

from __future__ import annotations

import json
import os
import shutil

import jax
import numpy as np
import pytest
from PIL import Image

from archive_store.archive import Archive, Status
from archive_store.store import ArchiveStore
from archive_store.tessellation import Grid
from evaluators.rollout import EvaluatorConfig, policy_keys
from services.archive.client import ArchiveClient
from services.archive.server import ArchiveServer
from services.archive.stores import create_store
from services.cli import build_parser, main
from services.run import playback as R
from services.run import render

T = 10
B = 6
SEED = 3
TOKEN = "replay-token"
GRID = Grid([5, 5, 5, 5])


def _files(directory: str) -> dict:
    return {name: open(os.path.join(directory, name), "rb").read() for name in sorted(os.listdir(directory))}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run directory whose archive holds the elites among B policies evaluated in one batch, each under its
    own key, and inserted with that key and slot as the coordinator records them: the elites of the first 3
    in the snapshot, the others' only in the journal."""
    evaluator = R.evaluator(EvaluatorConfig("ant_uni", episode_length=T))
    genotypes = np.asarray(evaluator.policy.init_genotypes(jax.random.PRNGKey(0), B))
    keys = policy_keys(jax.random.PRNGKey(SEED), B)
    slots = np.stack([np.arange(B), np.full(B, B)], axis=1)
    evaluation, _ = jax.device_get(evaluator(genotypes, keys))
    run_dir = str(tmp_path_factory.mktemp("run"))
    store = create_store(os.path.join(run_dir, "archive"), "ant_uni", GRID, episode_length=T)
    first, _ = store.insert("a", genotypes[:3], evaluation.fitness[:3], evaluation.descriptors[:3], origin="init",
                            eval_key=keys[:3], eval_slot=slots[:3])
    store.snapshot()
    second, _ = store.insert("b", genotypes[3:], evaluation.fitness[3:], evaluation.descriptors[3:], origin="init",
                             eval_key=keys[3:], eval_slot=slots[3:])
    store.close()
    reference = Archive(GRID, evaluator.genotype_size)  # what the store should hold
    reference.insert(genotypes[:3], evaluation.fitness[:3], evaluation.descriptors[:3])
    reference.insert(genotypes[3:], evaluation.fitness[3:], evaluation.descriptors[3:])
    cells = reference.filled_cells
    assert len(cells) >= 3 and first.count(Status.NEW) and second.count(Status.NEW)
    return {"dir": run_dir, "cells": cells, "genotypes": reference.genotypes[cells],
            "fitness": reference.fitness[cells], "descriptors": reference.descriptors[cells]}


def test_find_elite_best_cell_and_near_pick_the_right_rows(run):
    before = _files(os.path.join(run["dir"], "archive"))
    best = int(np.argmax(run["fitness"]))
    for elite in (R.find_elite(run["dir"]), R.find_elite(run["dir"], best=True)):
        assert elite.cell == run["cells"][best]
        np.testing.assert_array_equal(elite.genotype, run["genotypes"][best])
        assert elite.fitness == run["fitness"][best]
        assert (elite.task, elite.episode_length, elite.policy["hidden_sizes"]) == ("ant_uni", T, [64, 64])

    for i in range(len(run["cells"])):  # rows from the snapshot and from the journal
        elite = R.find_elite(run["dir"], cell=int(run["cells"][i]))
        np.testing.assert_array_equal(elite.genotype, run["genotypes"][i])
        np.testing.assert_array_equal(elite.descriptor, run["descriptors"][i])

    target = run["descriptors"][1] + 0.01
    nearest = int(np.argmin(np.linalg.norm(run["descriptors"] - target, axis=1)))
    assert R.find_elite(run["dir"], near=target.tolist()).cell == run["cells"][nearest]
    # the archive directory itself works too, and reading it wrote nothing
    assert R.find_elite(os.path.join(run["dir"], "archive")).cell == run["cells"][best]
    assert _files(os.path.join(run["dir"], "archive")) == before


def test_playback_reproduces_the_stored_fitness_and_descriptor_exactly(run):
    for i in range(len(run["cells"])):  # every elite, from the snapshot and from the journal
        elite = R.find_elite(run["dir"], cell=int(run["cells"][i]))
        out = R.play(elite)  # its own key, in its own slot of a batch of 6: bit for bit
        assert (out["key_from"], out["slot"], out["exact"]) == ("archive", list(elite.eval_slot), True)
        assert out["return"] == run["fitness"][i] and out["descriptor"] == run["descriptors"][i].tolist()
        assert out["steps"] == T and not out["terminated"]
    seeded = R.play(elite, seed=SEED + 1)  # another key: another initial state, another return
    assert (seeded["key_from"], seeded["exact"], seeded["slot"]) == ("seed", False, [0, 1])
    assert seeded["return"] != run["fitness"][i] and seeded["key"] == R.episode_key(SEED + 1).tolist()
    assert R.play(elite, key=R.episode_key(SEED + 1))["return"] == seeded["return"]  # the same key given raw
    with pytest.raises(ValueError, match="Gaussian-head"):
        R.play(elite, stochastic=True)


def test_an_elite_without_its_evaluation_recorded_replays_seed_0(run, tmp_path):
    """Archives written before elites recorded their key replay an episode of seed 0, and say so."""
    store = create_store(str(tmp_path / "archive"), "ant_uni", GRID, episode_length=T)
    store.insert("old", run["genotypes"][:1], run["fitness"][:1], run["descriptors"][:1], origin="init")
    store.close()
    elite = R.find_elite(str(tmp_path))
    assert elite.eval_key is None and elite.eval_slot is None
    out = R.play(elite)
    assert (out["key_from"], out["exact"], out["key"]) == ("seed", False, R.episode_key(0).tolist())


def test_bad_choices_get_precise_errors(run, tmp_path):
    d = run["dir"]
    with pytest.raises(ValueError, match=r"near must have 4 values \(the descriptor size of ant_uni\), got 3"):
        R.find_elite(d, near=[0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="finite"):
        R.find_elite(d, near=[0.1, float("nan"), 0.3, 0.4])
    with pytest.raises(ValueError, match=r"cell 625 is out of range: the archive has 625 cells \(0..624\)"):
        R.find_elite(d, cell=625)
    with pytest.raises(ValueError, match="out of range"):
        R.find_elite(d, cell=-1)
    empty_cell = next(c for c in range(625) if c not in set(run["cells"].tolist()))
    filled = len(run["cells"])
    with pytest.raises(LookupError, match=rf"cell {empty_cell} is empty \({filled} of 625 cells are filled\)"):
        R.find_elite(d, cell=empty_cell)
    with pytest.raises(ValueError, match="exactly one of cell, best or near"):
        R.find_elite(d, cell=0, best=True)
    with pytest.raises(FileNotFoundError, match="no archive in"):
        R.find_elite(str(tmp_path))
    create_store(str(tmp_path / "archive"), "ant_uni", GRID, episode_length=T).close()
    for kwargs in ({}, {"near": [0.5] * 4}):
        with pytest.raises(LookupError, match="is empty: no elite to play back"):
            R.find_elite(str(tmp_path), **kwargs)


def _cli(argv: list[str], capsys) -> tuple[int, str, str]:
    code = main(["playback", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_through_a_real_archive_service(run, tmp_path, capsys):
    directory = str(tmp_path / "served")
    shutil.copytree(os.path.join(run["dir"], "archive"), directory)
    server = ArchiveServer(ArchiveStore(directory), token=TOKEN)
    try:
        with ArchiveClient(server.address, token=TOKEN, timeout=10.0) as client:
            best = int(np.argmax(run["fitness"]))
            elite = R.find_elite(client)
            assert elite.cell == run["cells"][best] and (elite.task, elite.episode_length) == ("ant_uni", T)
            np.testing.assert_array_equal(elite.genotype, run["genotypes"][best])
            cell = int(run["cells"][1])
            assert R.find_elite(client, cell=cell).id == R.find_elite(run["dir"], cell=cell).id
            target = run["descriptors"][-1].tolist()
            assert R.find_elite(client, near=target).cell == run["cells"][-1]
            with pytest.raises(ValueError, match="near must have 4 values"):
                R.find_elite(client, near=[0.5, 0.5])
            empty_cell = next(c for c in range(625) if c not in set(run["cells"].tolist()))
            with pytest.raises(LookupError, match=f"cell {empty_cell} is empty"):
                R.find_elite(client, cell=empty_cell)
            with pytest.raises(ValueError, match="out of range"):
                R.find_elite(client, cell=10_000)
            assert R.play(elite)["return"] == run["fitness"][best]  # the key and slot came over the wire
        # a served directory can be read while the server runs (nothing is written to it)
        assert R.find_elite(directory).cell == run["cells"][best]

        code, out, _ = _cli(["--archive", server.address, "--token", TOKEN, "--json"], capsys)
        assert code == 0
        report = json.loads(out)
        assert report["cell"] == run["cells"][best] and report["exact"]
        assert report["return"] == report["stored_fitness"] == run["fitness"][best]
        code, _, err = _cli(["--archive", server.address, "--token", TOKEN, "--near", "0.5,0.5"], capsys)
        assert code == 1 and "near must have 4 values" in err
    finally:
        server.stop(grace=1.0)


def test_cli_on_a_run_directory(run, capsys):
    code, out, _ = _cli([run["dir"], "--cell", str(run["cells"][0])], capsys)
    assert code == 0
    slot = R.find_elite(run["dir"], cell=int(run["cells"][0])).eval_slot[0]
    assert f"cell {run['cells'][0]}" in out and f"its own evaluation (slot {slot} of 6, exact)" in out
    assert out.count(f"{run['fitness'][0]:.3f}") == 2  # the return and the stored fitness
    assert f"steps alive {T} of {T}" in out
    code, out, _ = _cli([run["dir"], "--seed", str(SEED), "--json"], capsys)
    report = json.loads(out)
    assert code == 0 and report["cell"] == run["cells"][int(np.argmax(run["fitness"]))] and report["steps"] == T
    assert report["key_from"] == "seed" and report["key"] == R.episode_key(SEED).tolist()
    code, _, err = _cli([], capsys)
    assert code == 2 and "exactly one source" in err
    code, _, err = _cli([run["dir"], "--archive", "127.0.0.1:1"], capsys)
    assert code == 2
    code, _, err = _cli([run["dir"], "--cell", "99999"], capsys)
    assert code == 1 and "out of range" in err
    with pytest.raises(SystemExit):  # argparse: --cell and --best are exclusive, --near needs numbers
        build_parser().parse_args(["playback", run["dir"], "--cell", "1", "--best"])
    with pytest.raises(SystemExit):
        build_parser().parse_args(["playback", run["dir"], "--near", "a,b"])


def _gl_available() -> bool:
    from evaluators.tasks import make_task

    try:
        render._renderer(make_task("ant_uni").mj_model, 16, 16).close()
        return True
    except RuntimeError:
        return False


def test_render_writes_a_gif_of_the_episode(run, tmp_path, capsys):
    elite = R.find_elite(run["dir"], best=True)
    with pytest.raises(ValueError, match=r"\.gif"):
        render.render(elite, str(tmp_path / "x.mp4"))
    code, out, err = _cli([run["dir"], "--seed", str(SEED), "--video", str(tmp_path / "x.mp4"), "--json"], capsys)
    assert code == 1 and ".gif" in err and json.loads(out)["steps"] == T  # the printout still comes
    if not _gl_available():
        pytest.skip("no OpenGL context (EGL/OSMesa) can be created here")
    qpos, ret = R.trajectory(elite, seed=SEED)
    assert qpos.shape[0] == T + 1 and ret == pytest.approx(R.play(elite, seed=SEED)["return"], rel=1e-5, abs=1e-4)
    path = render.render(elite, str(tmp_path / "elite.gif"), seed=SEED, width=160, height=120, fps=20)
    with Image.open(path) as gif:
        assert gif.size == (160, 120) and gif.n_frames == T + 1 and gif.info["duration"] == 50
        frames = []
        for i in (0, T):
            gif.seek(i)
            frames.append(np.asarray(gif.convert("RGB"), np.float32))
    assert frames[0].std() > 5 and np.abs(frames[0] - frames[1]).mean() > 0.5  # a scene, and it moves
    code, out, _ = _cli([run["dir"], "--video", str(tmp_path / "cli.gif"), "--width", "64", "--height", "48"], capsys)
    assert code == 0 and "video" in out and Image.open(tmp_path / "cli.gif").size == (64, 48)


@pytest.mark.skipif(bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")), reason="has a display")
@pytest.mark.filterwarnings("ignore")  # GLFW warns as it fails
def test_render_without_an_opengl_context_says_so(run, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MUJOCO_GL", "glfw")  # GLFW cannot make a context without a display
    elite = R.find_elite(run["dir"], best=True)
    with pytest.raises(RuntimeError,
                       match=r"rendering needs an OpenGL context \(EGL or OSMesa.*printout\) still works"):
        render.render(elite, str(tmp_path / "elite.gif"), seed=SEED)
    assert not os.path.exists(tmp_path / "elite.gif")
    code, out, err = _cli([run["dir"], "--seed", str(SEED), "--video", str(tmp_path / "elite.gif")], capsys)
    assert code == 1 and "rendering needs an OpenGL context" in err and f"steps alive {T} of {T}" in out
