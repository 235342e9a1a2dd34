"""The `gacqd` command line: `tasks` as a real subprocess, `evaluate` in the session's Ray."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from evaluators.tasks import make_task, task_names
from services.cli import main


def test_tasks_json_lists_every_task_with_its_sizes():
    out = subprocess.run([os.path.join(os.path.dirname(sys.executable), "gacqd"), "tasks", "--json"],
                         check=True, capture_output=True, text=True, timeout=120).stdout
    rows = {row["task"]: row for row in json.loads(out)}
    assert list(rows) == task_names()
    for name, row in rows.items():
        task = make_task(name)
        assert (row["obs_size"], row["action_size"], row["descriptor_size"]) == (
            task.obs_size, task.action_size, task.descriptor_size)
        assert row["episode_length"] == 1000
        assert row["solver"] == task.solver_settings()


def test_evaluate_json_reports_the_rollout_of_the_seeds_policies(ray_session, capsys):
    """`gacqd evaluate --seed 0`: the random policies of that seed, evaluated under its keys, exactly as the
    bare rollout evaluates them (one worker: the same batch of 8)."""
    import jax

    from evaluators.rollout import EvaluatorConfig, build_evaluator, policy_keys

    argv = ["evaluate", "--task", "ant_uni", "--batch-size", "8", "--episode-length", "50", "--seed", "0", "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    evaluator = build_evaluator(EvaluatorConfig("ant_uni", episode_length=50))
    genotypes_key, eval_key = jax.random.split(jax.random.PRNGKey(0))
    genotypes = np.asarray(evaluator.policy.init_genotypes(genotypes_key, 8))
    expected, _ = jax.device_get(evaluator(genotypes, policy_keys(eval_key, 8)))
    assert report["fitness"] == expected.fitness.tolist() and len(set(report["fitness"])) == 8
    assert report["descriptors"] == expected.descriptors.tolist()
    assert report["env_steps_per_s"] == pytest.approx(8 * 50 / report["seconds"])
    assert report["solver"] == evaluator.task.solver_settings()
    assert main(argv[:-3] + ["--seed", "1", "--json"]) == 0  # another seed, other policies
    assert json.loads(capsys.readouterr().out)["fitness"] != report["fitness"]


def test_bad_arguments_exit_with_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["evaluate", "--task", "ant_uni", "--batch-size", "0"])
    assert exit_info.value.code == 2
    assert "must be a positive integer" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["evaluate", "--task", "walker"])
    assert "invalid choice" in capsys.readouterr().err


def test_help_imports_nothing_heavy():
    """`gacqd --help` and every subcommand's help build the whole parser without JAX, MuJoCo, Ray, NumPy or
    SciPy (it took 3.3 s when building it imported them); each subcommand imports them when it runs."""
    probe = ("import sys; from services.cli import build_parser; build_parser(); print(sorted(m for m in "
             "('jax', 'mujoco', 'ray', 'numpy', 'scipy', 'grpc', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True, timeout=60).stdout
    assert out.strip() == "[]"
    gacqd = os.path.join(os.path.dirname(sys.executable), "gacqd")
    for command in ([], ["run"], ["archive", "serve"], ["compare"], ["playback"]):
        shown = subprocess.run([gacqd, *command, "--help"], capture_output=True, text=True, timeout=60)
        assert shown.returncode == 0 and shown.stdout.startswith("usage: gacqd")


@pytest.mark.parametrize("host", ["0.0.0.0", "10.87.0.1", "archive.example"])
def test_archive_serve_beyond_loopback_needs_a_token_or_tls(host, tmp_path, capsys):
    """Refused before anything is created or bound: one line naming the host and the ways out."""
    assert main(["archive", "serve", "--dir", str(tmp_path / "a"), "--host", host, "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert re.fullmatch(f"gacqd archive serve: --host {host} is reachable beyond this machine.*--token.*--insecure\n",
                        err)
    assert not os.path.exists(tmp_path / "a")


def test_which_hosts_need_a_token_or_tls():
    from services.common.arguments import exposure_problem

    assert exposure_problem("127.0.0.1", False, False, False) is None
    assert exposure_problem("::1", False, False, False) is None
    assert exposure_problem("localhost", False, False, False) is None
    assert exposure_problem("0.0.0.0", True, False, False) is None  # a token
    assert exposure_problem("0.0.0.0", False, True, False) is None  # TLS
    assert exposure_problem("0.0.0.0", False, False, True) is None  # --insecure, said out loud
    assert "--insecure" in exposure_problem("0.0.0.0", False, False, False)


def test_run_and_resume_take_the_archive_clients_tls_options():
    from services.cli import build_parser

    for command in (["run", "--preset", "map-elites"], ["resume", "somewhere"]):
        args = build_parser().parse_args([*command, "--archive", "h:1", "--tls-ca", "ca.pem"])
        assert args.tls_ca == "ca.pem" and not args.tls
        assert build_parser().parse_args([*command, "--tls"]).tls


def test_archive_query_names_the_origins_as_export_does(tmp_path, capsys):
    """`archive query` printed origins as codes (`[1]`) where `archive export` writes names (`ga`)."""
    import csv

    from archive_store.tessellation import Grid
    from services.archive.client import ArchiveClient
    from services.archive.server import ArchiveServer
    from services.archive.stores import create_store

    store = create_store(str(tmp_path / "archive"), "ant_uni", Grid([2, 2, 2, 2]), episode_length=10)
    server = ArchiveServer(store)
    try:
        with ArchiveClient(server.address) as client:
            genotypes = np.zeros((2, client.info()["genotype_size"]), np.float32)
            client.insert(genotypes, np.array([1.0, 2.0], np.float32), np.array([[0.1] * 4, [0.9] * 4], np.float32),
                          origin=["ga", "pg"])
        assert main(["archive", "query", "--archive", server.address, "--top", "2"]) == 0
        assert json.loads(capsys.readouterr().out)["origin"] == ["pg", "ga"]
        assert main(["archive", "export", "--archive", server.address, "--out", str(tmp_path / "e.csv")]) == 0
        with open(tmp_path / "e.csv") as f:
            assert sorted(row["origin"] for row in csv.DictReader(f)) == ["ga", "pg"]
    finally:
        server.stop()


def test_the_view_beyond_loopback_is_refused_for_what_it_shows(tmp_path, capsys):
    """The view only reads: its refusal said anyone could "read and write the archive"."""
    assert main(["view", str(tmp_path), "--host", "0.0.0.0"]) == 2
    err = capsys.readouterr().err
    assert "--view-token" in err and "see the run and its archive" in err and "write" not in err


def _help(*command: str) -> str:
    """The `--help` of `gacqd COMMAND`, its whitespace collapsed (argparse wraps lines)."""
    import contextlib
    import io

    from services.cli import build_parser

    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        build_parser().parse_args([*command, "--help"])
    return re.sub(r"\s+", " ", out.getvalue())


def test_help_shows_every_default_once():
    """`archive serve --help` names the preset's values of the options it leaves to the preset (it showed none);
    `playback --help` shows no `(default: True)` beside --deterministic, and the GIF's size."""
    serve = _help("archive", "serve")
    for text in ("(default: pga-me-td3;", "start state (default: the preset's, 0)",
                 "k-means (default: the preset's, 0)", "T (default: the preset's, 1000)"):
        assert text in serve, text
    playback = _help("playback")
    assert "GIF width in pixels (default: 320)" in playback and "GIF height in pixels (default: 240)" in playback
    assert "(default: True)" not in playback
