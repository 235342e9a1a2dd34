"""What a new user meets, command by command, through the real `gacqd` processes: expected failures are one
line and a non-zero exit (no traceback, no folder left that looks like a run, no files for a server that
could not listen), SIGTERM to the run's process group checkpoints, a finished run answers `resume` at once
and takes a larger budget, and the help, the task table and the messages say what they should.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import time
import tomllib

import pytest
from processes import gacqd, kill_tree, wait_for_rows
from test_run import TINY, B

from services.common import config as cfg
from services.run.pipelines import resolve
from services.run.run_dir import RunDirectory

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
SETTINGS = [a for s in TINY if not s.startswith("budget.") for a in ("--set", s)]


def _one_line_error(result: subprocess.CompletedProcess, command: str, message: str) -> None:
    assert result.returncode != 0, result.stdout
    assert "Traceback" not in result.stderr, result.stderr
    assert re.fullmatch(f"gacqd {command}: .*{message}.*\n", result.stderr), result.stderr


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(gacqd(*args), capture_output=True, text=True, timeout=timeout, env=ENV)


def test_expected_errors_are_one_line_and_leave_nothing_behind(tmp_path):
    _one_line_error(_run("resume", str(tmp_path / "missing")), "resume", "does not exist")
    _one_line_error(_run("resume", str(tmp_path)), "resume", "is not a run directory")
    bad = _run("run", "--set", "task.name=nope", "--run-dir", str(tmp_path / "nope"))
    _one_line_error(bad, "run", re.escape("task.name must be one of ['ant_uni'"))
    assert not os.path.exists(tmp_path / "nope")
    _one_line_error(_run("run", "--set", "task.name=nope", "--show-config"), "run", "task.name must be one of")
    _one_line_error(_run("run", "--set", "batch_size=0", "--show-config"), "run", "batch_size must be >= 1, got 0")
    _one_line_error(_run("run", "--set", "learner.batch_size=64", "--show-config"), "run",
                    "'learner.batch_size' is now 'learner.minibatch_size'")  # the minibatch's old name
    assert "batch_size: batch_size" not in _run("run", "--set", "batch_size=0", "--show-config").stderr

    with socket.socket() as taken:  # a port in use: refused before the archive's files are made
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = _run("archive", "serve", "--dir", str(tmp_path / "archive"), "--port", str(port))
    _one_line_error(result, "archive serve", f"could not listen on 127.0.0.1:{port}")
    assert not os.path.exists(tmp_path / "archive")

    a_file = tmp_path / "a-file"
    a_file.write_text("")
    served = _run("archive", "serve", "--dir", str(a_file))
    _one_line_error(served, "archive serve", "is a file, not a folder")
    assert served.returncode == 2
    resumed = _run("resume", str(a_file))
    _one_line_error(resumed, "resume", "is a file, not a run's folder")
    for command in ("compare", "playback"):  # refusals exit 2, as every command's
        missing = _run(command, str(tmp_path / "nope"))
        _one_line_error(missing, command, "nope")
        assert missing.returncode == 2, (command, missing.returncode)
    unreachable = ["--archive", "127.0.0.1:1", "--token", "t"]  # refused before anything connects
    for selectors, message in [([], "give exactly one of --cells, --nearest, --top or --box-low with --box-high"),
                               (["--box-high", "1,1"], "--box-high needs --box-low"),
                               (["--top", "2", "--cells", "1"], "give exactly one of")]:
        query = _run("archive", "query", *unreachable, *selectors, timeout=30)
        _one_line_error(query, "archive query", message)
        assert query.returncode == 2


@pytest.mark.parametrize("argv, command, message", [
    (["run", "--generations", "-5"], "run", "argument --generations: must be a positive integer, got -5"),
    (["run", "--task", "nope"], "run", "argument --task: invalid choice: 'nope'"),
    (["run", "--evaluations", "abc"], "run", "argument --evaluations"),
    (["evaluate", "--batch-size", "0"], "evaluate", "argument --batch-size"),
    (["archive", "query", "--archive", "127.0.0.1:1", "--top", "x"], "archive query", "argument --top"),
])
def test_a_usage_error_is_one_line_naming_the_help(argv, command, message):
    """argparse's errors: one line, `see gacqd CMD --help`, exit 2 (they printed 8 lines of usage first)."""
    result = _run(*argv, timeout=30)
    assert result.returncode == 2 and result.stdout == ""
    _one_line_error(result, command, re.escape(message) + f".*\\(see gacqd {command} --help\\)")


def test_the_help_names_every_algorithm_and_each_options_default():
    assert "CrossQ" in _run("--help").stdout  # one of the four actor-critic modules
    shown = _run("evaluate", "--help").stdout
    for option, default in [("--batch-size", "8"), ("--episode-length", "1000"), ("--policy-head", "deterministic")]:
        assert re.search(rf"{option} \S+\s+.*\(default: {default}\)", shown), (option, shown)


def test_the_views_ssh_hint_names_its_port(tmp_path):
    """`gacqd view`'s tunnel hint gives the port it listens on (it printed a literal PORT)."""
    run = RunDirectory(str(tmp_path / "run"))
    run.create(cfg.resolve("map-elites", TINY))
    proc = subprocess.Popen(gacqd("view", run.path, "--port", "0"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=ENV)
    try:
        url = proc.stdout.readline().split(" at ")[-1].strip()
        port = url.rstrip("/").rsplit(":", 1)[-1]
        hint = proc.stderr.readline()
        while "ssh -L" not in hint and hint:
            hint = proc.stderr.readline()
        assert port.isdigit() and f"ssh -L {port}:127.0.0.1:{port} " in hint, (url, hint)
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_an_unreachable_ray_address_is_refused_in_one_line_at_once(tmp_path):
    """`--address HOST:PORT` where no Ray cluster listens: one line and exit 2 within 2 s, nothing made (it hung,
    Ray's 'Failed to connect to GCS' every ~35 s); an address without a port is refused as well."""
    start = time.monotonic()
    result = _run("run", "--address", "127.0.0.1:1", "--set", "pipeline=sync", "--run-dir", str(tmp_path / "r"),
                  timeout=30)
    assert time.monotonic() - start < 2.0 and result.returncode == 2
    _one_line_error(result, "run", "no Ray cluster answers at 127.0.0.1:1")
    assert not os.path.exists(tmp_path / "r")
    portless = _run("run", "--address", "somewhere", "--set", "pipeline=sync", "--run-dir", str(tmp_path / "r"))
    _one_line_error(portless, "run", "HOST:PORT")


def test_help_shows_defaults_and_examples_and_show_config_only_what_a_run_reads():
    def shown(*command: str) -> str:  # the help, its lines joined as argparse wraps them
        return " ".join(_run(*command, "--help").stdout.split())

    top = shown()
    assert "examples: gacqd run --preset pga-me-td3" in top and "gacqd resume runs/RUN_DIR --generations 60" in top
    run_help = shown("run")
    assert "a preset (see `gacqd run --list-presets`) (default: pga-me-td3)" in run_help
    assert "1,000,000 evaluations" in run_help and "example: gacqd run" in run_help
    assert "(default: 50051)" in shown("archive", "serve") and "(default: None)" not in run_help
    td3 = tomllib.loads(_run("run", "--preset", "pga-me-td3", "--show-config").stdout)
    assert "alpha_init" not in td3["learner"]["actor_critic"] and "single_policy" not in td3
    assert td3["learner"]["actor_critic"]["policy_noise"] == 0.2 and "num_workers" not in td3.get("evaluation", {})
    sac = tomllib.loads(_run("run", "--preset", "pga-me-sac", "--show-config").stdout)
    assert "policy_noise" not in sac["learner"]["actor_critic"] and sac["learner"]["actor_critic"]["alpha_init"] == 1.0
    assert td3["pipeline"] == "device"  # auto, resolved on this machine of no GPU (services.run.pipelines)
    assert cfg.from_dict(cfg.RunConfig, td3) == resolve(cfg.resolve("pga-me-td3"))  # the same config back


def test_a_set_key_the_run_never_reads_is_warned_of():
    crossq = _run("run", "--preset", "pga-me-crossq", "--set", "learner.actor_critic.tau=0.01", "--set",
                  "learner.actor_critic.policy_noise=0.3", "--set", "evaluation.num_workers=2", "--set",
                  "pipeline=device", "--show-config")
    assert crossq.returncode == 0 and crossq.stderr == (
        "gacqd run: warning: --set learner.actor_critic.tau, evaluation.num_workers: never read by a run of crossq in "
        "gac mode on the device pipeline\n")  # no target networks; one process, no workers; policy_noise is read
    assert tomllib.loads(crossq.stdout)["learner"]["actor_critic"]["tau"] == 0.01  # kept, as given
    assert _run("run", "--set", "learner.actor_critic.tau=0.01", "--show-config").stderr == ""  # TD3 reads it
    assert cfg.ignored_keys(cfg.resolve("crossq"), ["variation.p_pg=0.1", "learner.pg_steps=3",
                                                    "single_policy.warmup_steps=5", "variation"]) == [
        "variation.p_pg", "learner.pg_steps", "variation"]


def test_the_task_table_is_whole_in_a_pipe_and_quiet(tmp_path):
    result = subprocess.run(gacqd("tasks"), capture_output=True, text=True, timeout=120, env=ENV, cwd=tmp_path)
    assert result.returncode == 0 and "halfcheetah_uni" in result.stdout and "walker2d_uni" in result.stdout
    assert "settotalmass" not in result.stdout + result.stderr  # MuJoCo's warning for brax's half_cheetah.xml
    assert os.listdir(tmp_path) == []  # no MUJOCO_LOG.TXT in the working folder


def test_sigterm_to_the_process_group_checkpoints_and_resume_takes_a_larger_budget(tmp_path):
    """SIGTERM to the run's whole process group (as `timeout`, Slurm or a container stop send it): the driver
    checkpoints through Ray's processes, which run in sessions of their own, and says which generation it
    saved; the resumed run, its budget extended by `--generations`, finishes it. Resuming the finished run
    answers at once, before any service starts."""
    run_dir = str(tmp_path / "run")
    proc = subprocess.Popen(gacqd("run", "--preset", "pga-me-td3", "--generations", "5", "--run-dir", run_dir,
                                  "--quiet", *SETTINGS), env=ENV, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    run = RunDirectory(run_dir)
    try:
        wait_for_rows(proc, run, 2)
        os.killpg(proc.pid, signal.SIGTERM)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            kill_tree(proc)
    checkpoint = run.load_checkpoint()[0]
    saved = checkpoint["generation"]
    assert proc.returncode == 130 and 2 <= saved < 5 and "learner" in checkpoint, out
    assert f"interrupted: checkpoint of generation {saved} written ({saved * B} evaluations)" in out
    assert "each generation: 8 evaluations of up to 10 steps; the learner's train() of G = 3 loops: 6 critic" in out

    resumed = _run("resume", run_dir, "--generations", "6", "--quiet", timeout=600)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert [r["generation"] for r in run.rows()] == list(range(6)) and run.open()[0].budget.generations == 6
    assert "done, the generation budget (6) reached: 6 generations, 48 evaluations" in resumed.stdout

    start = time.monotonic()
    finished = _run("resume", run_dir)
    _one_line_error(finished, "resume", r"has finished: the generation budget \(6\) is reached.*--generations N")
    assert time.monotonic() - start < 15  # no Ray, no compilation


def test_the_progress_line_names_the_metrics_rows_generation_and_counts_those_done():
    """The line said `gen 10/50` of the row whose `generation` (metrics.csv, from 0) is 9."""
    import io

    from services.run.progress import Progress

    stream = io.StringIO()
    progress = Progress(cfg.resolve("pga-me-td3", ["budget.generations=50"]), stream=stream)
    progress({"generation": 9, "evaluations": 1280, "qd_score": 1.0, "coverage": 2.0, "max_fitness": 3.0,
              "time_generation": 1.5, "env_steps_per_s": 10.0, "time": 15.0})
    assert re.match(r"gen +9 +\(10/50\) +evals +1,280", stream.getvalue())


def test_the_package_license_is_an_spdx_expression():
    """setuptools deprecates the `project.license` table (builds fail from 2027-02)."""
    with open(os.path.join(os.path.dirname(os.path.dirname(__file__)), "pyproject.toml"), "rb") as f:
        assert tomllib.load(f)["project"]["license"] == "Apache-2.0"


@pytest.mark.parametrize("relative", ["report", os.path.join("out", "report")])
def test_compare_prints_its_output_folder_as_given(relative, tmp_path):
    from test_compare import write_run

    finals = {"qd_score": 10.0, "coverage": 20.0, "max_fitness": 3.0}
    runs = [write_run(str(tmp_path / "runs"), "pga-me-td3", "ant_uni", seed, finals) for seed in (0, 1)]
    result = subprocess.run(gacqd("compare", *runs, "--out", relative), capture_output=True, text=True, timeout=120,
                            env=ENV, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"wrote {os.path.join(relative, 'compare.json')}" in result.stdout and str(tmp_path) not in result.stdout


def test_make_run_gpu_installs_the_locked_jaxs_cuda_plugin_and_make_test_stays_on_the_cpu():
    """A GPU user had no install step: `make` installed the locked CPU jax, CUDA only in Docker's image."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(root, "requirements.lock")) as f:
        jax_version = next(line.split("==")[1].strip() for line in f if line.startswith("jax=="))

    def make(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["make", "-n", *args], cwd=root, capture_output=True, text=True, timeout=60)

    run = make("run", "GPU=cuda12", "RUN_DIR=runs/x")
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    install = next(i for i, line in enumerate(lines) if f'"jax[cuda12]=={jax_version}"' in line)
    assert lines[install].startswith(".venv/bin/python -m pip install") and "--constraint requirements.lock" in \
        lines[install]
    assert install < next(i for i, line in enumerate(lines) if "bin/gacqd run" in line)  # into .venv, before the run
    assert "cuda13" in make("run", "GPU=cuda13").stdout
    test = make("test", "GPU=cuda12")
    assert "cuda" not in test.stdout and "JAX_PLATFORMS=cpu .venv/bin/python -m pytest" in test.stdout
    wrong = make("run", "GPU=cuda11")
    assert wrong.returncode != 0 and "GPU must be cuda12 or cuda13" in wrong.stderr and "'cuda11'" in wrong.stderr


def test_a_resume_compiles_nothing_its_run_did_not(tmp_path):
    """A resume loads the traced generation and its executable from the caches its run filled: no new compiled
    program (a resumed learner state's uncommitted arrays gave the generation another cache key, 19 s here)."""
    env = {**ENV, "GACQD_JAX_CACHE": str(tmp_path / "cache")}
    run_dir = str(tmp_path / "run")
    settings = [a for s in TINY if not s.startswith(("budget.", "pipeline")) for a in ("--set", s)]
    first = subprocess.run(gacqd("run", "--preset", "pga-me-td3", "--generations", "2", "--run-dir", run_dir,
                                 "--quiet", *settings), capture_output=True, text=True, timeout=600, env=env)
    assert first.returncode == 0, first.stderr[-2000:]
    cached = sorted(os.listdir(tmp_path / "cache"))
    resumed = subprocess.run(gacqd("resume", run_dir, "--generations", "3", "--quiet"), capture_output=True,
                             text=True, timeout=600, env=env)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert sorted(os.listdir(tmp_path / "cache")) == cached
