"""What a checkpoint costs a generation: its seconds and the bytes it writes, against the generation's seconds.

    python -m benchmarks.checkpoint_cost --configs makerun:device paper:device --generations 6 \
        --label after --out benchmarks/results/checkpoint_cost_cpu.json

A configuration is SETTINGS:PIPELINE; SETTINGS `makerun` is `make run`'s (pga-me-td3 on ant_uni, B = 32, T = 100, G
= 150), `paper` the paper's B = 128, T = 1000 (G = 150) and `large` a GPU's one-program generation, B = 16,384, T =
1000 (G = 150 a generation: its B x T rows exceed the replay's 10^6, so each checkpoint writes the whole buffer).
Each is a real `gacqd run` in a process of its own, checkpointing every generation (the default), with the `--set`
overrides given. A checkpoint's seconds are `RunState.write_checkpoint`'s (the learner's part read from its device
or process, the files written and synced), wherever it runs (the device loop writes on a thread of its own), and
its bytes the sizes of the files it wrote or rewrote in RUN_DIR/checkpoints/. The record also holds the run's bytes
moved per evaluation (`benchmarks.transfers.per_evaluation`: host <-> device and between processes, the
checkpoints' reads included). Only interfaces that were there before the replay went into every checkpoint are
used, so an older checkout measures its own cost: `--label` names which.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

from benchmarks.common import add_job_argument, answered_job, card_name, run_each, versions

SETTINGS = {
    "makerun": ["task.episode_length=100", "batch_size=32", "learner.num_loops=150"],
    "paper": ["task.episode_length=1000", "batch_size=128", "learner.num_loops=150"],
    "large": ["task.episode_length=1000", "batch_size=16384", "learner.num_loops=150"],  # a GPU's one program
}


def _files(folder: str) -> dict[str, tuple[int, int]]:
    out = {}
    for name in os.listdir(folder):
        path = os.path.join(folder, name)
        if os.path.isfile(path):
            stat = os.stat(path)
            out[name] = (stat.st_mtime_ns, stat.st_size)
    return out


def one(args, spec: str, root: str) -> dict:
    """Run one configuration in this process with its checkpoints timed and weighed; its record."""
    from benchmarks.transfers import per_evaluation
    from services.common import config as cfg
    from services.run.run_dir import RunDirectory
    from services.run.session import execute
    from services.run.state import RunState

    settings, pipeline = spec.split(":")
    measured: list[dict] = []
    write_checkpoint = RunState.write_checkpoint

    def measured_write(self, checkpoint, learner_part):
        before = _files(self.run.checkpoints)
        start = time.perf_counter()
        write_checkpoint(self, checkpoint, learner_part)
        seconds = time.perf_counter() - start
        after = _files(self.run.checkpoints)
        written = sum(size for name, (mtime, size) in after.items() if before.get(name, (None,))[0] != mtime)
        measured.append({"generation": checkpoint["generation"], "seconds": seconds, "bytes": written})

    RunState.write_checkpoint = measured_write
    config = cfg.resolve("pga-me-td3", [*SETTINGS[settings], f"pipeline={pipeline}", "budget.evaluations=0",
                                        f"budget.generations={args.generations}", f"seed={args.seed}", *args.set],
                         task="ant_uni")
    summary = execute(config, os.path.join(root, spec.replace(":", "_")), quiet=True)
    run = RunDirectory(summary["run_dir"])
    rows = run.rows()
    with open(run.transfers) as f:
        moved = per_evaluation(json.load(f))
    steady = [m for m in measured if m["generation"] >= 2]  # past the first generations' warm-up
    generation = statistics.median(r["time_generation"] for r in rows[1:])
    seconds = statistics.median(m["seconds"] for m in steady)
    return {"config": spec, "label": args.label, "pipeline": summary["pipeline"], "batch_size": config.batch_size,
            "episode_length": config.task.episode_length, "replay_capacity": config.learner.replay_capacity,
            "generations": args.generations, "card": card_name(), "devices": summary["devices"],
            "median_generation_seconds": generation, "median_checkpoint_seconds": seconds,
            "median_checkpoint_bytes": statistics.median(m["bytes"] for m in steady),
            "checkpoint_share_of_generation": seconds / generation,
            "host_device_bytes_per_evaluation": moved["host_device_bytes_per_evaluation"],
            "between_processes_bytes_per_evaluation": moved["bytes_per_evaluation"]["from_process"],
            "checkpoints": measured, "versions": versions()}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", default=["makerun:device", "paper:device"])
    parser.add_argument("--generations", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], help="a config override for every configuration")
    parser.add_argument("--label", default="", help="what the checkout measured is (e.g. before, after)")
    parser.add_argument("--out", default=None, help="records file; records of other labels in it are kept")
    add_job_argument(parser)
    args = parser.parse_args(argv)
    if answered_job(args, one):
        return 0
    root = tempfile.mkdtemp(prefix="gacqd-checkpoint-cost-")
    records = []
    if args.out and os.path.exists(args.out):
        with open(args.out) as f:
            records = [r for r in json.load(f) if r["label"] != args.label]
    def describe(spec: str, r: dict) -> str:
        return (f"{args.label} {spec}: a checkpoint {r['median_checkpoint_seconds'] * 1e3:.0f} ms and "
                f"{r['median_checkpoint_bytes'] / 1e6:.2f} MB, a generation {r['median_generation_seconds']:.2f} s "
                f"({100 * r['checkpoint_share_of_generation']:.1f} %)")

    run_each("benchmarks.checkpoint_cost", argv, args.configs, root, args.out, records, describe)
    return 0


if __name__ == "__main__":
    sys.exit(main())
