"""Whole runs, sync against async: evaluations/s, seconds per generation, phases and staleness.

    python -m benchmarks.end_to_end --task ant_uni --modes sync async --slots 128 1024 4096 --G 150 \
        --seconds 60 --out benchmarks/results/end_to_end.json

Each configuration is a real `gacqd run` (pga-me-td3 at the paper's sizes unless told: B = 128, T = 1000)
in a fresh run directory, for `--seconds` of wall-clock after its compile. The rates leave out the first
generations (`--skip`, and for async the blocks it takes to fill the slots once), which pay for first calls.
A record is written after each configuration; configurations past `--deadline` seconds are left out, so a
device call always returns what it measured.

`--quality SEEDS`: instead, SEEDS seeds each of the modes at one slot count, each to `--evaluations`; writes
every run directory under `--runs` and their comparison (at equal evaluations and at equal wall-clock).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

import numpy as np

from benchmarks.common import card_name, versions, write_records
from services.run import metrics as M


def run_config(task: str, mode: str, slots: int, loops: int, batch_size: int, episode_length: int, seed: int,
               budget: list[str], extra: list[str]):
    from services.common import config as cfg

    return cfg.resolve("pga-me-td3", [f"pipeline={mode}", f"evaluation.slots={slots}", f"learner.num_loops={loops}",
                                      f"batch_size={batch_size}", f"task.episode_length={episode_length}",
                                      f"seed={seed}", "budget.evaluations=0", *budget, *extra], task=task)


def measure(rows: list[dict], skip: int) -> dict:
    """Rates and per-generation figures over the rows after the first `skip`."""
    from services.run.profile import profile

    if len(rows) < skip + 2:
        raise RuntimeError(f"only {len(rows)} generations ran: too few to measure after skipping {skip}")
    first, last, kept = rows[skip], rows[-1], rows[skip + 1:]
    seconds = last[M.TIME] - first[M.TIME]
    prof = profile(kept, "async" if M.SLOT_OCCUPANCY in last else "sync")
    return {"evaluations_per_s": (last[M.EVALUATIONS] - first[M.EVALUATIONS]) / seconds,
            "seconds_per_generation": float(np.median([r[M.TIME_GENERATION] for r in kept])),
            "phase_seconds": {p: float(np.mean([r.get(M.phase(p), 0.0) for r in kept])) for p in M.PHASES},
            "staleness_p50": prof["staleness"]["archive"]["p50"], "staleness_max": prof["staleness"]["archive"]["max"],
            "learner_staleness_p50": prof["staleness"]["learner"]["p50"],
            "learner_staleness_max": prof["staleness"]["learner"]["max"],
            "idle_share": prof["idle_share"], "generations_measured": len(kept),
            "learner_steps_per_s": float(np.median([r[M.LEARNER_STEPS_PER_S] for r in kept
                                                    if r.get(M.LEARNER_STEPS_PER_S)] or [math.nan]))}


def one(args, mode: str, slots: int, loops: int, root: str) -> dict:
    from services.run.run_dir import RunDirectory
    from services.run.session import execute

    config = run_config(args.task, mode, slots, loops, args.batch_size, args.episode_length, 0,
                        [f"budget.time_limit={args.seconds}s"], args.set)
    name = f"{mode}_n{slots}_g{loops}"
    start = time.perf_counter()
    summary = execute(config, os.path.join(root, name), quiet=True)
    rows = RunDirectory(summary["run_dir"]).rows()
    skip = args.skip + (math.ceil(slots / args.batch_size) if mode == "async" else 0)
    record = {"mode": mode, "slots": slots if mode == "async" else None, "G": loops, "task": args.task,
              "batch_size": args.batch_size, "episode_length": args.episode_length, "card": card_name(),
              **measure(rows, min(skip, len(rows) - 2)), "generations": len(rows),
              "evaluations": rows[-1][M.EVALUATIONS], "wall_s": time.perf_counter() - start,
              "chunk_steps": config.evaluation.chunk_steps, "chunks_per_poll": config.evaluation.chunks_per_poll}
    return record


def quality(args, root: str) -> list[dict]:
    """SEEDS seeds of each mode to the same evaluations; the run directories and their comparison."""
    from services.run.compare import compare
    from services.run.run_dir import RunDirectory
    from services.run.session import execute

    records = []
    for seed in range(args.quality):
        for mode in args.modes:
            config = run_config(args.task, mode, args.slots[0], args.G[0], args.batch_size, args.episode_length, seed,
                                [f"budget.evaluations={args.evaluations}"], args.set)
            run_dir = os.path.join(root, f"{mode}_s{seed}")
            summary = execute(config, run_dir, quiet=True)
            finals = {k: summary[k] for k in (M.EVALUATIONS, *M.CURVES)}
            records.append({"mode": mode, "seed": seed, "run_dir": run_dir, **finals,
                            "seconds": RunDirectory(run_dir).rows()[-1][M.TIME]})
            print(records[-1], file=sys.stderr, flush=True)
    result = compare([r["run_dir"] for r in records], os.path.join(root, "compare"))
    runs = {r["run_dir"]: RunDirectory(r["run_dir"]).rows() for r in records}
    t_equal = min(rows[-1][M.TIME] for rows in runs.values())  # every run had reached this wall-clock
    for r in records:
        rows = runs[r["run_dir"]]
        reached = [row for row in rows if row[M.TIME] <= t_equal] or rows[:1]
        r["at_equal_time"] = {M.TIME: t_equal, **{k: reached[-1][k] for k in (M.EVALUATIONS, M.QD_SCORE,
                                                                              M.MAX_FITNESS)}}
    return [{"quality": records, "tests": result["tests"], "summary": result["summary"], "card": card_name()}]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="ant_uni")
    parser.add_argument("--modes", nargs="+", default=["sync", "async"], choices=["sync", "async"])
    parser.add_argument("--slots", nargs="+", type=int, default=[128, 1024, 4096])
    parser.add_argument("--G", nargs="+", type=int, default=[150])
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--episode-length", type=int, default=1000)
    parser.add_argument("--seconds", type=int, default=60, help="wall-clock per configuration, after its compile")
    parser.add_argument("--skip", type=int, default=2, help="first generations left out of the rates")
    parser.add_argument("--set", nargs="*", default=[], help="more config overrides, key=value")
    parser.add_argument("--quality", type=int, default=0, help="seeds per mode for the quality comparison")
    parser.add_argument("--evaluations", type=int, default=50_000, help="budget of each quality run")
    parser.add_argument("--runs", default=None, help="where the run directories go (default: a temp folder)")
    parser.add_argument("--deadline", type=float, default=math.inf, help="seconds after which no new one starts")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    root = args.runs or tempfile.mkdtemp(prefix="gacqd-e2e-")
    os.makedirs(root, exist_ok=True)
    if args.quality:
        write_records(args.out, quality(args, root))
        return 0
    start, records = time.monotonic(), []
    for loops in args.G:
        for mode in args.modes:
            for slots in (args.slots if mode == "async" else [args.batch_size]):
                if time.monotonic() - start > args.deadline:
                    print(f"deadline: {mode} N={slots} G={loops} left out", file=sys.stderr, flush=True)
                    continue
                try:
                    records.append({**one(args, mode, slots, loops, root), "versions": versions()})
                except Exception as err:  # noqa: BLE001 -- one failed configuration must not lose the others
                    print(f"{mode} N={slots} G={loops} failed: {type(err).__name__}: {err}", file=sys.stderr,
                          flush=True)
                    continue
                r = records[-1]
                print(f"{args.task} {mode:5} N={slots:>5} G={loops:>5}: {r['evaluations_per_s']:8.1f} evaluations/s, "
                      f"{r['seconds_per_generation']:.3f} s/gen, staleness p50 {r['staleness_p50']:g} max "
                      f"{r['staleness_max']:g}", file=sys.stderr, flush=True)
                write_records(args.out, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
