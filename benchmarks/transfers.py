"""Bytes moved and programs compiled per pipeline: host to device, device to host and between processes per
evaluation; the programs a run compiles and the seconds its compile takes.

    python -m benchmarks.transfers --task ant_uni --configs device:32 sync:32 --evaluations 320 \
        --episode-length 100 --out benchmarks/results/transfers_cpu.json

Each configuration (`device:B` or `sync:B`, as in `benchmarks.time_to_quality`) is a real `gacqd run`
(pga-me-td3) to `--evaluations`, in a process of its own with an empty compilation cache that keeps every program
(so its files count the programs the run's processes compiled, the Ray workers' included, and the compile is a
cold one); its processes count the bytes where they move them (`learner.runtime.transfers`) and the run writes them to
`RUN_DIR/transfers.json`. Checkpoints are off (they move the learner state once a generation in every pipeline
alike), so the figures are the pipeline's own. On a CPU the "device" is the host's memory, but the copies and
their sizes are those a GPU would make.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

from benchmarks.common import add_job_argument, answered_job, run_each
from benchmarks.time_to_quality import parse_config, pipeline_overrides

KINDS = ("to_device", "to_host", "from_process")


def per_evaluation(transfers: dict) -> dict:
    """The sessions' bytes and calls summed over processes, and per evaluation, by kind."""
    evaluations = sum(s["evaluations"] for s in transfers["sessions"])
    totals = {k: 0 for k in KINDS}
    calls = {k: 0 for k in KINDS}
    processes = {}
    for session in transfers["sessions"]:
        for p in session["processes"]:
            name = p["process"].split()[0]  # "evaluator 0" and "evaluator 1" count as the evaluators'
            mine = processes.setdefault(name, {k: 0 for k in KINDS})
            for k in KINDS:
                totals[k] += p[k]
                calls[k] += p[f"{k}_calls"]
                mine[k] += p[k]
    return {"evaluations": evaluations,
            "bytes_per_evaluation": {k: v / evaluations for k, v in totals.items()},
            "host_device_bytes_per_evaluation": (totals["to_device"] + totals["to_host"]) / evaluations,
            "calls_per_evaluation": {k: v / evaluations for k, v in calls.items()},
            "per_process_bytes_per_evaluation": {n: {k: v / evaluations for k, v in p.items()}
                                                 for n, p in processes.items()}}


def one(args, spec: str, root: str) -> dict:
    """Run one configuration in this process (a cold cache of its own); its record."""
    cache = tempfile.mkdtemp(prefix="cache-", dir=root)
    from learner.runtime.cluster import use_compilation_cache

    use_compilation_cache(cache)
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"  # keep every program: its files count them
    from benchmarks.common import card_name, versions
    from services.common import config as cfg
    from services.run.run_dir import RunDirectory
    from services.run.session import execute

    config = cfg.resolve("pga-me-td3", [
        *pipeline_overrides(spec, args.batch_size, args.G), f"task.episode_length={args.episode_length}",
        f"budget.evaluations={args.evaluations}", f"checkpoint.every={10**9}", f"seed={args.seed}"], task=args.task)
    summary = execute(config, os.path.join(root, spec.replace(":", "_")), quiet=True)
    with open(RunDirectory(summary["run_dir"]).transfers) as f:
        measured = per_evaluation(json.load(f))
    programs = [name for name in os.listdir(cache) if os.path.isfile(os.path.join(cache, name))]
    return {"task": args.task, "config": spec, "pipeline": summary["pipeline"], "batch_size": config.batch_size,
            "episode_length": args.episode_length, "G": args.G, "card": card_name(), "devices": summary["devices"],
            "pid": os.getpid(), **measured, "programs_compiled": len(programs),
            "compile_seconds": summary["compile_seconds"], "versions": versions()}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="ant_uni")
    parser.add_argument("--configs", nargs="+", type=parse_config, default=["device:32", "sync:32"])
    parser.add_argument("--batch-size", type=int, default=32, help="the B that --G is given for")
    parser.add_argument("--G", type=int, default=150, help="critic loops per --batch-size offspring")
    parser.add_argument("--episode-length", type=int, default=100)
    parser.add_argument("--evaluations", type=int, default=320)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    add_job_argument(parser)
    args = parser.parse_args(argv)
    if answered_job(args, one):
        return 0
    root = tempfile.mkdtemp(prefix="gacqd-transfers-")

    def describe(spec: str, r: dict) -> str:
        return (f"{spec}: {r['evaluations']} evaluations, host<->device "
                f"{r['host_device_bytes_per_evaluation'] / 1e3:.1f} kB and between processes "
                f"{r['bytes_per_evaluation']['from_process'] / 1e3:.1f} kB per evaluation; "
                f"{r['programs_compiled']} programs compiled in {r['compile_seconds']:.1f} s")

    run_each("benchmarks.transfers", argv, args.configs, root, args.out, [], describe)
    return 0


if __name__ == "__main__":
    sys.exit(main())
