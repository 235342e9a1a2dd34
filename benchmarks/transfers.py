"""Bytes moved per evaluation, per pipeline: host to device, device to host and between processes.

    python -m benchmarks.transfers --task ant_uni --configs sync:32 tick:32 async:32 --evaluations 640 \
        --episode-length 250 --out benchmarks/results/transfers_cpu.json

Each configuration (`sync:B`, `tick:N[:RHO]`, `async:N[:R]` as in `benchmarks.time_to_quality`) is a real
`gacqd run` (pga-me-td3) to `--evaluations`; its processes count the bytes where they move them
(`learner.transfers`) and the run writes them to `RUN_DIR/transfers.json`. Checkpoints are off (they move the
learner state once a generation in every pipeline alike), so the figures are the pipeline's own. On a CPU the
"device" is the host's memory, but the copies and their sizes are those a GPU would make.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

from benchmarks.common import card_name, versions, write_records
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
    from services.common import config as cfg
    from services.run.run_dir import RunDirectory
    from services.run.session import execute

    config = cfg.resolve("pga-me-td3", [
        *pipeline_overrides(spec, args.batch_size, args.G), f"task.episode_length={args.episode_length}",
        f"budget.evaluations={args.evaluations}", f"checkpoint.every={10**9}", f"seed={args.seed}"], task=args.task)
    summary = execute(config, os.path.join(root, spec.replace(":", "_")), quiet=True)
    with open(RunDirectory(summary["run_dir"]).transfers) as f:
        measured = per_evaluation(json.load(f))
    return {"task": args.task, "config": spec, "pipeline": config.pipeline, "batch_size": config.batch_size,
            "episode_length": args.episode_length, "G": args.G, "card": card_name(), **measured,
            "versions": versions()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="ant_uni")
    parser.add_argument("--configs", nargs="+", type=parse_config, default=["sync:32", "tick:32", "async:32"])
    parser.add_argument("--batch-size", type=int, default=32, help="B of the tick and async configurations")
    parser.add_argument("--G", type=int, default=150, help="critic loops per --batch-size offspring")
    parser.add_argument("--episode-length", type=int, default=250)
    parser.add_argument("--evaluations", type=int, default=640)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    root = tempfile.mkdtemp(prefix="gacqd-transfers-")
    records = []
    for spec in args.configs:
        records.append(one(args, spec, root))
        r = records[-1]
        print(f"{spec}: {r['evaluations']} evaluations, host<->device "
              f"{r['host_device_bytes_per_evaluation'] / 1e3:.1f} kB and between processes "
              f"{r['bytes_per_evaluation']['from_process'] / 1e3:.1f} kB per evaluation", file=sys.stderr, flush=True)
        write_records(args.out, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
