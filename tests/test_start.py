"""Starting: everything a command can check is checked before Ray, JAX or MuJoCo load (each refusal one line,
exit code 2, in about a second), `gacqd archive serve` listens without JAX or MuJoCo, and the project's
packages import each other one way (no package imports one that imports it back)."""

from __future__ import annotations

import ast
import os
import pathlib
import re
import resource
import subprocess
import sys
import time

import pytest
from processes import gacqd

from archive_store.tessellation import CVT
from services.archive.server import ArchiveServer
from services.archive.stores import create_store
from services.common import config as cfg
from services.run import metrics as M
from services.run.run_dir import RunDirectory

ROOT = pathlib.Path(__file__).resolve().parents[1]
HEAVY = ("jax", "jaxlib", "mujoco", "ray", "flax", "optax", "scipy", "sklearn")
T = 10
TOKEN = "secret"


def _started(*args: str, env: dict | None = None) -> tuple[subprocess.CompletedProcess, list[str], float]:
    """`gacqd ARGS` under `python -X importtime`: the finished process, the top-level packages it imported and
    the CPU seconds it used (its own: other tests running beside it do not count)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    result = subprocess.run([sys.executable, "-X", "importtime", *gacqd(*args)[1:]], capture_output=True, text=True,
                            timeout=120, env=env)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    imported = {line.split("|")[-1].strip().split(".")[0] for line in result.stderr.splitlines()
                if line.startswith("import time:")}
    result.stderr = "".join(line + "\n" for line in result.stderr.splitlines() if not line.startswith("import time:"))
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return result, sorted(imported & set(HEAVY)), cpu


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """An archive service for runs of T = 10 (the map-elites preset's policies), token required."""
    config = cfg.resolve("map-elites", [f"task.episode_length={T}"])
    store = create_store(str(tmp_path_factory.mktemp("served") / "archive"), "ant_uni", CVT(32, 4, seed=0), T,
                         config.policy_spec.to_dict(), start_key=config.start_key)
    server = ArchiveServer(store, token=TOKEN)
    yield server.address
    server.stop()


def _closed_port() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"127.0.0.1:{s.getsockname()[1]}"


@pytest.mark.parametrize("case", ["unreachable", "token", "episode_length", "run_dir", "config"])
def test_a_run_is_refused_before_anything_starts(case, served, tmp_path):
    """Each refusal a run can know before it starts is one line, exit code 2, within 2 s of CPU, with no JAX,
    MuJoCo or Ray imported and no run directory left (they took 18-25 s, after Ray and the actors had
    started, and the archive's mismatch was a traceback)."""
    archive = ["--archive", served, "--token", TOKEN, "--preset", "map-elites"]
    args, message = {
        "unreachable": (["--archive", _closed_port()], "no archive service answers at 127.0.0.1:"),
        "token": (["--archive", served, "--token", "wrong", "--preset", "map-elites"], "refused this run's token"),
        "episode_length": ([*archive, "--set", "task.episode_length=20"], "holds episode_length=10, this run needs 20"),
        "run_dir": ([*archive, "--set", f"task.episode_length={T}", "--run-dir", str(ROOT)], "is not empty"),
        "config": (["--set", "task.episode_length=0"], "episode_length must be >= 1"),
    }[case]
    run_dir = [] if case == "run_dir" else ["--run-dir", str(tmp_path / "run")]
    result, heavy, cpu = _started("run", *args, *run_dir)
    assert result.returncode == 2, result.stderr
    assert re.fullmatch(f"gacqd run: [^\n]*{re.escape(message)}[^\n]*\n", result.stderr), result.stderr
    assert heavy == [] and cpu < 2.0, (heavy, cpu)
    assert not os.path.exists(tmp_path / "run")


def test_resume_of_a_finished_run_answers_at_once(tmp_path):
    """`gacqd resume` of a run at its budget says so from its files (it imported JAX, MJX and Ray first: 9 s)."""
    config = cfg.resolve("map-elites", [f"task.episode_length={T}", "budget.generations=2"])
    run = RunDirectory(str(tmp_path / "run"))
    run.create(config)
    run.write_rows([{M.GENERATION: g, M.EVALUATIONS: 8 * (g + 1), M.TIME: 1.0 + g} for g in range(2)])
    run.save_checkpoint({"generation": 2, "evaluations": 16, "elapsed": 2.0}, None)
    result, heavy, cpu = _started("resume", run.path)
    assert result.returncode == 2 and "has finished: the generation budget (2) is reached" in result.stderr
    assert len(result.stderr.splitlines()) == 1 and heavy == [] and cpu < 2.0, (result.stderr, heavy, cpu)


def test_a_run_that_used_a_remote_archive_resumes_only_with_it(tmp_path):
    """Resumed without --archive, a run whose elites are in a remote service would have gone on with an empty
    embedded archive of its own: refused, naming the address."""
    config = cfg.resolve("map-elites", [f"task.episode_length={T}", "budget.generations=5"])
    run = RunDirectory(str(tmp_path / "run"))
    run.create(config)
    run.record_archive("127.0.0.1:5")
    result, heavy, cpu = _started("resume", run.path)
    assert result.returncode == 2 and heavy == [], (result.stderr, heavy)
    assert "used the archive service at 127.0.0.1:5: resume it with --archive 127.0.0.1:5" in result.stderr
    assert len(result.stderr.splitlines()) == 1 and not os.path.exists(run.archive)


def test_archive_serve_listens_without_jax_or_mujoco(tmp_path):
    """A new archive (its CVT cached) and an existing one: listening at once, nothing of JAX, MuJoCo, SciPy or
    scikit-learn imported, and nothing on stderr but the archive's own lines (it took 9.8 s to load JAX and
    the MJX model for two sizes, and logged "Unable to initialize backend 'tpu'" and JAX's device)."""
    env = {**os.environ, "GACQD_JAX_CACHE": str(tmp_path / "cache")}
    for directory in ("first", "second", "first"):  # the first computes the CVT; then cached; then recovered
        log = tmp_path / f"{directory}.err"  # a file: the import times would fill a pipe and stop the server
        with open(log, "w") as stderr:
            proc = subprocess.Popen([sys.executable, "-X", "importtime", *gacqd(
                "archive", "serve", "--dir", str(tmp_path / directory), "--port", "0", "--set",
                "archive.cvt_cells=64", "--set", f"task.episode_length={T}")[1:]], stdout=subprocess.PIPE,
                stderr=stderr, text=True, env=env)
            try:
                start = time.monotonic()
                line = proc.stdout.readline()
                listened = time.monotonic() - start
            finally:
                proc.terminate()
                proc.communicate(timeout=60)
        err = log.read_text()
        assert line.startswith("listening 127.0.0.1:"), err
        imported = {row.split("|")[-1].strip().split(".")[0] for row in err.splitlines() if row.startswith("import")}
        own = [row for row in err.splitlines() if not row.startswith("import time:")]
        if directory == "second":
            assert not imported & set(HEAVY), imported & set(HEAVY)
            assert listened < 5.0  # ~0.4 s on a quiet 2-core CPU (benchmarks/startup.py)
        assert not [row for row in own if "tpu" in row or "JAX" in row or "device" in row], own
        assert any("listening on 127.0.0.1:" in row for row in own), own


def _project_modules() -> dict[str, pathlib.Path]:
    modules = {}
    for package in ("archive_store", "evaluators", "learner", "services"):
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _package_of(module: str, modules: dict[str, pathlib.Path]) -> str:
    """The innermost package holding `module` (a package's own modules belong to it)."""
    path = modules[module]
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def test_no_package_imports_one_that_imports_it_back():
    """Over every import of the project's modules, lazy ones inside functions included: the packages' graph has
    no cycle (services.archive imported services.run for the config and the store's creation, and
    services.common's parent module services.arguments imported services.archive back)."""
    modules = _project_modules()
    edges: dict[str, set[str]] = {}
    for module, path in modules.items():
        source = _package_of(module, modules)
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module] + [f"{node.module}.{a.name}" for a in node.names]
                     if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else [])
            for name in names:
                if name in modules and _package_of(name, modules) != source:
                    edges.setdefault(source, set()).add(_package_of(name, modules))
    reaches: dict[str, set[str]] = {}

    def reach(package: str, seen: tuple[str, ...] = ()) -> set[str]:
        if package not in reaches:
            out = set()
            for target in edges.get(package, ()):
                if target not in seen:
                    out |= {target} | reach(target, (*seen, package))
            reaches[package] = out
        return reaches[package]

    cycles = sorted(p for p in edges if p in reach(p))
    assert cycles == [], {p: sorted(edges[p]) for p in cycles}
    assert "services.run" not in reach("services.archive")


def test_each_shared_block_is_written_once():
    """The blocks the code once wrote several times have one home each (their names or settings appear once
    in the project's source): the JSON conversion of NumPy values, Ray's JAX actor set-up, the default preset,
    the listen checks, and archive creation."""
    sources = {path: path.read_text() for path in _project_modules().values()}
    once = {r"def _?jsonable\(": "archive_store/serialization.py",
            r"\"XLA_PYTHON_CLIENT_PREALLOCATE\"": "learner/runtime/actors.py",
            r"DEFAULT_PRESET = ": "services/common/config.py",
            r"def exposure_problem\(": "services/common/arguments.py",
            r"def create_store\(": "services/archive/stores.py",
            r"def (archive_)?mismatch\(": "services/archive/stores.py"}
    for pattern, home in once.items():
        found = [str(p.relative_to(ROOT)) for p, text in sources.items() if re.search(pattern, text)]
        assert found == [home], (pattern, found)


def test_the_layout_names_every_module():
    """docs/architecture.md's layout lists each module of the packages and deploy/ (it left out learner/programs.py,
    services/view/commands.py, deploy/check_configs.py and deploy/wait_for_cluster.py)."""
    readme = (ROOT / "docs" / "architecture.md").read_text()
    layout = readme.split("## Layout", 1)[1].split("```")[1]
    files = [p for package in ("archive_store", "evaluators", "learner", "services", "deploy")
             for p in (ROOT / package).rglob("*.py") if p.name != "__init__.py"]
    missing = [str(p.relative_to(ROOT)) for p in files if p.name not in layout]
    assert missing == []


def test_the_readme_reads_in_two_minutes():
    """No paragraph of the README longer than six lines (its first-run paragraph was fifteen), its two commands
    first, with what they need in the paragraph after them, and a GPU install named."""
    text = (ROOT / "README.md").read_text()
    prose = re.sub(r"```.*?```", "", text, flags=re.S)  # code blocks are not paragraphs
    paragraphs = [p.splitlines() for p in re.split(r"\n\s*\n", prose) if p.strip()]
    longest = max((p for p in paragraphs if not p[0].startswith(("|", "#", "- "))), key=len)
    assert len(longest) <= 6, longest
    commands = text.split("```")[1]
    assert "make run" in commands and "make test" in commands
    assert "Python >= 3.11" in text.split("```")[2].split("\n\n")[1] and "make run GPU=cuda12" in text


def test_the_run_layer_loads_jax_only_once_its_checks_passed():
    """The session, its checks, the budget, the progress line and the pipelines' table import nothing heavy
    (session.py held the progress line, the services, GPU placement, archive opening and the resume check, and
    imported JAX, MJX and Ray with them); the loops and the processes load them."""
    probe = ("import sys; import services.run.session, services.run.preflight, services.run.progress, "
             "services.run.budget, services.run.pipelines, services.run.commands, services.archive.commands; "
             f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "[]", out.stdout


def test_a_runs_driver_never_loads_mujoco():
    """What the driver of a Ray run imports (the loops, the pools' driver halves, the learner's actor class)
    loads JAX and Flax but not MuJoCo or MJX: those load in the evaluator processes only (the pools built a
    rollout in the driver, loading the model, and the loops imported `evaluators.rollout` for its types)."""
    probe = ("import sys; import services.run.sync_loop, evaluators.pool, learner.service; "
             "print(sorted(m for m in ('mujoco', 'mujoco.mjx', 'evaluators.rollout', 'evaluators.tasks') "
             "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "[]", out.stdout
