"""Time to quality: QD-score, coverage and max fitness at wall-clock marks and at equal evaluations, per pipeline.

    python -m benchmarks.time_to_quality --tasks ant_uni --configs device:4096 sync:4096 --G 150 --seeds 0 \
        --marks 30 60 120 --require-backend gpu --out benchmarks/results/time_to_quality.json

A configuration is `PIPELINE:B[:LOOPS]`: a run of that pipeline (`device` or `sync`) and batch B, or `qdax:B`,
QDax 0.5.0's PGA-ME at batch B (`benchmarks.parity`'s run: 300 critic steps a generation, whatever B; compiled
ahead, like this project's runs). Every one but QDax's is a real `gacqd run` (pga-me-td3, T =
`--episode-length`), each in a process of its own (JAX picks its backend once per
process: a configuration after another must not inherit its choice), for the last wall-clock mark after its
compile, or until `--evaluations`. G is the critic loops of a generation of `--batch-size` offspring and is
scaled with the batch (a run of B = 1024 at G = 150 runs 1,200 loops a generation), so every configuration
trains the same critic steps per evaluation, unless LOOPS fixes a configuration's loops per generation
(QDax's way: `device:16384:150` trains 150 loops a generation at any B). The wall-clock of a row is the run's own
(compile left out). Per
record: the devices its processes computed on (and `backend`, the evaluators'), the curves at each mark (the
last row at or before it), at each evaluation mark (the first row at or past it), evaluations/s over the run,
mean phase seconds, and the seconds each configuration took to reach the QD-score that `sync:B` (B =
`--batch-size`) reached at `--reference` evaluations with the same task, G and seed. With
`--require-backend gpu` a run that computed elsewhere is refused, not recorded. A record is written after each
run; runs that would start past `--deadline` seconds are left out.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

import numpy as np

from services.run import metrics as M

PIPELINES = ("device", "sync", "qdax")


def parse_config(spec: str) -> str:
    """`PIPELINE:B[:LOOPS]` or `qdax:B`, checked."""
    pipeline, *fields = spec.split(":")
    ok = (pipeline in PIPELINES and 1 <= len(fields) <= (1 if pipeline == "qdax" else 2)
          and all(f.isdigit() for f in fields) and int(fields[0]) >= 1)
    if not ok:
        raise argparse.ArgumentTypeError(f"a configuration is device:B[:LOOPS], sync:B[:LOOPS] or qdax:B (positive "
                                         f"ints), got {spec!r}")
    return spec


def pipeline_overrides(spec: str, batch_size: int, loops: int) -> list[str]:
    """The config overrides of a configuration (`parse_config`'s): its pipeline and batch, and G: its LOOPS a
    generation, else `loops` per `batch_size` evaluations (`learner.loops_batch`)."""
    pipeline, size, *fixed = spec.split(":")
    budget = [f"learner.num_loops={fixed[0]}", "learner.loops_batch=0"] if fixed else [
        f"learner.num_loops={loops}", f"learner.loops_batch={batch_size}"]
    return [f"pipeline={pipeline}", f"batch_size={size}", *budget]


def run_config(args, task: str, spec: str, loops: int, seed: int):
    from services.common import config as cfg

    budget = [f"budget.time_limit={max(args.marks)}s", f"budget.evaluations={args.evaluations}"]
    return cfg.resolve("pga-me-td3", [*pipeline_overrides(spec, args.batch_size, loops),
                                      f"task.episode_length={args.episode_length}", f"seed={seed}", *budget, *args.set],
                       task=task)


def curves(row: dict) -> dict:
    return {M.EVALUATIONS: row[M.EVALUATIONS], M.TIME: row[M.TIME], **{k: row[k] for k in M.CURVES}}


def at_marks(rows: list[dict], marks: list[float], evaluation_marks: list[int]) -> tuple[dict, dict]:
    """The curves at each wall-clock mark (None before the first row or past the run's end) and at each
    evaluation mark (None where the run did not get there)."""
    times = [r[M.TIME] for r in rows]
    at_seconds = {}
    for mark in marks:
        i = int(np.searchsorted(times, mark, side="right")) - 1
        at_seconds[str(mark)] = curves(rows[i]) if i >= 0 and times[-1] >= mark else None
    evaluations = [r[M.EVALUATIONS] for r in rows]
    at_evaluations = {}
    for mark in evaluation_marks:
        i = int(np.searchsorted(evaluations, mark, side="left"))
        at_evaluations[str(mark)] = curves(rows[i]) if i < len(rows) else None
    return at_seconds, at_evaluations


def one(args, task: str, spec: str, loops: int, seed: int, root: str) -> dict:
    """Run one configuration in this process; its record."""
    from benchmarks.common import card_name, versions
    from services.run.profile import profile
    from services.run.run_dir import RunDirectory
    from services.run.session import execute

    if spec.startswith("qdax:"):
        return one_qdax(args, task, spec, loops, seed)
    config = run_config(args, task, spec, loops, seed)
    name = f"{task}_{spec.replace(':', '_')}_g{loops}_s{seed}"
    start = time.perf_counter()
    summary = execute(config, os.path.join(root, name), quiet=True)
    wall = time.perf_counter() - start
    rows = RunDirectory(summary["run_dir"]).rows()
    prof = profile(rows, summary["pipeline"])
    at_seconds, at_evaluations = at_marks(rows, args.marks, args.evaluation_marks)
    step = max(1, len(rows) // 200)  # the curve for plots, at most ~200 points
    devices = summary["devices"]
    evaluators = devices.get("evaluators", devices["driver"])
    return {"task": task, "config": spec, "pipeline": summary["pipeline"], "batch_size": config.batch_size, "G": loops,
            "loops_per_generation": config.learner.for_batch(config.batch_size).num_loops, "seed": seed,
            "episode_length": args.episode_length,
            "card": card_name(), "devices": devices, "backend": evaluators[0].split(":")[0], "pid": os.getpid(),
            "evaluations": rows[-1][M.EVALUATIONS], "seconds": rows[-1][M.TIME],
            "compile_and_start_s": wall - rows[-1][M.TIME], "evaluations_per_s": prof["evaluations_per_s"],
            "phase_seconds_per_generation": {p: v["median_per_generation"] for p, v in prof["phases"].items()},
            "at_seconds": at_seconds, "at_evaluations": at_evaluations,
            "curve": [curves(r) for r in rows[::step] + ([rows[-1]] if (len(rows) - 1) % step else [])],
            "versions": versions()}


def one_qdax(args, task: str, spec: str, loops: int, seed: int) -> dict:
    """QDax's PGA-ME (`benchmarks.parity.run_qdax`) in this process; its record."""
    import jax

    from benchmarks.common import card_name, versions
    from benchmarks.parity import run_qdax
    from learner.runtime.transfers import device_name

    batch = int(spec.split(":")[1])
    evaluations = args.evaluations or batch * 10**6
    settings = {"task": task, "batch_size": batch, "episode_length": args.episode_length, "cells": 1024,
                "evaluations": evaluations - evaluations % batch, "iso_sigma": 0.01, "line_sigma": 0.1,
                "cvt_samples": 50_000}
    start = time.perf_counter()
    rows = [{M.EVALUATIONS: r["evaluations"], M.TIME: r["time"], **{k: r[k] for k in M.CURVES}}
            for r in run_qdax(settings, seed, seconds=max(args.marks))]
    wall = time.perf_counter() - start
    at_seconds, at_evaluations = at_marks(rows, args.marks, args.evaluation_marks)
    return {"task": task, "config": spec, "pipeline": "qdax", "batch_size": batch, "G": loops,
            "loops_per_generation": 150, "seed": seed, "episode_length": args.episode_length, "card": card_name(),
            "devices": {"driver": [device_name()]}, "backend": jax.default_backend(), "pid": os.getpid(),
            "evaluations": rows[-1][M.EVALUATIONS], "seconds": rows[-1][M.TIME],
            "compile_and_start_s": wall - rows[-1][M.TIME],
            "evaluations_per_s": rows[-1][M.EVALUATIONS] / rows[-1][M.TIME],
            "at_seconds": at_seconds, "at_evaluations": at_evaluations, "curve": rows, "versions": versions()}


def seconds_to_reach(records: list[dict], reference: int, batch_size: int) -> None:
    """Each record's seconds to reach its reference run's QD-score at `reference` evaluations (None if never)."""
    for r in records:
        ref = next((x for x in records if (x["task"], x["G"], x["seed"]) == (r["task"], r["G"], r["seed"])
                    and x["config"] == f"sync:{batch_size}"), None)
        target = ref and ref["at_evaluations"].get(str(reference))
        r["reference"] = None if not target else {"config": ref["config"], "evaluations": reference,
                                                  M.QD_SCORE: target[M.QD_SCORE], M.TIME: target[M.TIME]}
        reached = [p for p in r["curve"] if target and p[M.QD_SCORE] >= target[M.QD_SCORE]]
        r["seconds_to_reference"] = reached[0][M.TIME] if reached else None


def plot(records: list[dict], path: str) -> None:
    """QD-score against wall-clock and against evaluations, a row of two panels per (task, G)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = sorted({(r["task"], r["G"]) for r in records})
    fig, axes = plt.subplots(len(groups), 2, figsize=(11, 3.6 * len(groups)), squeeze=False)
    for (task, loops), (by_time, by_evals) in zip(groups, axes):
        for r in (r for r in records if (r["task"], r["G"]) == (task, loops)):
            label = f"{r['config']} (seed {r['seed']})"
            qd = [p[M.QD_SCORE] for p in r["curve"]]
            by_time.plot([p[M.TIME] for p in r["curve"]], qd, label=label)
            by_evals.plot([p[M.EVALUATIONS] for p in r["curve"]], qd, label=label)
        by_time.set(title=f"{task}, G = {loops}", xlabel="wall-clock after compile (s)", ylabel="QD-score")
        by_evals.set(title=f"{task}, G = {loops}", xlabel="evaluations", ylabel="QD-score")
        by_time.legend(fontsize=7)
    fig.suptitle(f"time to quality on {records[0]['card']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    from benchmarks.common import add_job_argument, answered_job, in_own_process, write_records

    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["ant_uni"])
    parser.add_argument("--configs", nargs="+", type=parse_config, default=["device:128", "sync:128"])
    parser.add_argument("--G", nargs="+", type=int, default=[150], help="critic loops per --batch-size offspring")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--episode-length", type=int, default=1000)
    parser.add_argument("--marks", nargs="+", type=float, default=[30, 60, 120, 300], help="wall-clock marks (s)")
    parser.add_argument("--evaluation-marks", nargs="+", type=int, default=[1024, 2048, 5120, 7680, 10240])
    parser.add_argument("--evaluations", type=int, default=0, help="also stop a run here (0: the time mark only)")
    parser.add_argument("--reference", type=int, default=7680, help="evaluations of the sync run whose QD-score "
                        "every configuration is timed to reach")
    parser.add_argument("--set", nargs="*", default=[], help="more config overrides, key=value")
    parser.add_argument("--runs", default=None, help="where the run directories go (default: a temp folder)")
    parser.add_argument("--deadline", type=float, default=math.inf, help="seconds after which no new run starts")
    parser.add_argument("--require-backend", default=None, choices=["gpu", "cpu"],
                        help="refuse to record a run whose evaluators computed on another backend")
    parser.add_argument("--out", default=None)
    parser.add_argument("--plot", default=None, help="a PNG of QD-score against wall-clock and evaluations")
    add_job_argument(parser)
    args = parser.parse_args(argv)
    if answered_job(args, one):
        return 0
    root = args.runs or tempfile.mkdtemp(prefix="gacqd-ttq-")
    os.makedirs(root, exist_ok=True)
    start, records, failed = time.monotonic(), [], 0
    for task in args.tasks:
        for loops in args.G:
            for seed in args.seeds:
                for spec in args.configs:
                    what = f"{task} {spec} G={loops} seed {seed}"
                    if time.monotonic() - start > args.deadline:
                        print(f"deadline: {what} left out", file=sys.stderr, flush=True)
                        continue
                    try:
                        record = in_own_process("benchmarks.time_to_quality", argv, {
                            "task": task, "spec": spec, "loops": loops, "seed": seed, "root": root})
                    except Exception as err:  # noqa: BLE001 -- one failed run must not lose the others
                        print(f"{what} failed: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
                        failed += 1
                        continue
                    if args.require_backend and record["backend"] != args.require_backend:
                        print(f"{what} refused: it computed on {record['devices']}, not on the {args.require_backend}",
                              file=sys.stderr, flush=True)
                        failed += 1
                        continue
                    records.append(record)
                    seconds_to_reach(records, args.reference, args.batch_size)
                    print(f"{what}: {record['evaluations']} evaluations in {record['seconds']:.1f} s "
                          f"({record['evaluations_per_s']:.1f}/s) on {record['backend']}, QD-score "
                          f"{record['curve'][-1][M.QD_SCORE]:.1f}", file=sys.stderr, flush=True)
                    write_records(args.out, records)
                    if args.plot:
                        plot(records, args.plot)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
