"""What every benchmark records: the card, the package versions, the records file."""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from importlib import metadata

import jax


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """The median wall-clock seconds of `repeats` calls of `fn`, after one untimed call (compilation and
    first-call costs)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def card_name() -> str:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=30, check=True).stdout.strip().splitlines()
        return out[0] if out else jax.devices()[0].device_kind
    except (OSError, subprocess.SubprocessError):
        return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def versions() -> dict[str, str]:
    names = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "ray", "flax")
    found = {}
    for name in names:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "missing"
    return {"python": platform.python_version(), **found}


def add_job_argument(parser) -> None:
    """The hidden `--one JOB` of a benchmark's child process (`in_own_process`)."""
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)


def answered_job(args, one: Callable[..., dict]) -> bool:
    """In a child process (`--one JOB` given): print `one(args, **JOB)`, the record its parent reads; whether it
    was one."""
    if not args.one:
        return False
    print(json.dumps(one(args, **json.loads(args.one))))
    return True


def in_own_process(module: str, argv: list[str], job: dict) -> dict:
    """`python -m MODULE ARGV --one JOB` in a process of its own (JAX picks its backend once per process, so one
    configuration must not inherit another's), its record read back from the last line it prints."""
    command = [sys.executable, "-m", module, *argv, "--one", json.dumps(job)]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"exit code {done.returncode}: {done.stderr.strip().splitlines()[-3:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def run_each(module: str, argv: list[str], specs: list[str], root: str, out: str | None, records: list[dict],
             describe: Callable[[str, dict], str]) -> list[dict]:
    """Each configuration `spec` of `specs` in a process of its own (`in_own_process`, job {spec, root}), its record
    added to `records` and written to `out` as it comes, and `describe(spec, record)` printed to stderr."""
    for spec in specs:
        records.append(in_own_process(module, argv, {"spec": spec, "root": root}))
        print(describe(spec, records[-1]), file=sys.stderr, flush=True)
        write_records(out, records)
    return records


def write_records(path: str | None, records: list[dict]) -> None:
    """Write the records as a JSON list (no-op without a path)."""
    if path:
        with open(path, "w") as f:
            json.dump(records, f, indent=2)
