"""What the code says once: the run directory read only through `RunDirectory`, one JSON conversion, one
insert decision, the wire's constants beside the wire, and elite playback called playback (read from the
source, so a second copy fails here)."""

from __future__ import annotations

import ast
import inspect
import os

from archive_store.archive import Archive
from services.run import playback

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("archive_store", "services", "learner", "evaluators", "benchmarks", "deploy")
RUN_FILES = {"config.toml", "run.json", "metrics.jsonl", "metrics.csv", "archive", "archive.address", "checkpoints",
             "plots"}


def tree(path: str) -> ast.Module:
    with open(os.path.join(ROOT, path), encoding="utf-8") as f:
        return ast.parse(f.read())


def modules() -> list[str]:
    return [os.path.relpath(os.path.join(d, name), ROOT) for package in PACKAGES
            for d, _, names in os.walk(os.path.join(ROOT, package)) for name in names if name.endswith(".py")]


def test_the_run_directory_is_read_only_through_run_directory():
    """No module but run_dir.py names a file of a run directory in a path it builds or opens."""
    for path in ("services/run/compare.py", "services/view/server.py", "services/run/playback.py",
                 "benchmarks/reproduce/studies.py"):
        for node in ast.walk(tree(path)):
            if isinstance(node, ast.Call) and ast.unparse(node.func) in ("os.path.join", "open", "os.path.exists"):
                named = {a.value for a in node.args if isinstance(a, ast.Constant)} & RUN_FILES
                assert not named, f"{path}:{node.lineno} builds the path of {named} itself"


def test_jsonable_is_written_once():
    defined = [(path, node.name) for path in modules() for node in ast.walk(tree(path))
               if isinstance(node, ast.FunctionDef) and node.name.lstrip("_") == "jsonable"]
    assert defined == [("archive_store/serialization.py", "jsonable")]


def test_the_insert_decision_is_written_once_and_the_client_needs_no_server():
    client = tree("services/archive/client.py")
    names = {n.id for n in ast.walk(client) if isinstance(n, ast.Name)}
    assert "plan_insert" in names and "best_per_cell" not in names  # the archive's own rule, not a copy
    assert "plan_insert(" in inspect.getsource(Archive.plan)
    imported = {n.module for n in ast.walk(client) if isinstance(n, ast.ImportFrom)}
    assert "services.archive.server" not in imported  # its constants are the wire's


def test_elite_playback_is_called_playback():
    assert "replay" not in Archive.__doc__
    pool = tree("evaluators/pool.py")
    result = next(n for n in ast.walk(pool) if isinstance(n, ast.ClassDef) and n.name == "PoolResult")
    assert "replay" not in ast.get_docstring(result)
    with open(os.path.join(ROOT, "docs", "configuration.md"), encoding="utf-8") as f:
        assert "replay" not in next(line for line in f if line.startswith("| `task.start`"))
    for function in (playback.evaluator_config, playback.rollout):
        assert "run" not in inspect.signature(function).parameters  # a Playback is not a run directory
