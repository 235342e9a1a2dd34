"""`gacqd profile RUN_DIR`: where a run's time went, per phase of its generations, from its metrics rows.

Each row has the generation's wall-clock seconds (`time_generation`) and its phases' (`time_select`,
`time_vary`, `time_train`, `time_evaluate`, `time_insert`, `time_learn`, `time_checkpoint`); what the phases
do not cover is the coordinator's own bookkeeping. In the `sync` pipeline the phases run one after another,
so each service idles while the others work: the evaluators outside `evaluate`, the learner outside `vary`
and `learn` (single-policy: outside `train`). Offspring are made from the archive and learner of their own
generation, so their staleness is 0.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

PHASES = ("select", "vary", "train", "evaluate", "insert", "learn", "checkpoint")


def profile(rows: list[dict], pipeline: str = "sync") -> dict:
    """Seconds per phase (total, share of the run's, median per generation), the services' idle shares,
    the run's rate, and the staleness distribution, from a run's metrics rows."""
    if pipeline != "sync":
        raise ValueError(f"profiles are for the sync pipeline so far, got {pipeline!r}")
    if not rows:
        raise ValueError("the run has no metrics rows yet: no generation has finished")
    total = float(sum(r["time_generation"] for r in rows))
    phases = {}
    for phase in PHASES:
        seconds = [r[f"time_{phase}"] for r in rows if f"time_{phase}" in r]
        if seconds:
            phases[phase] = {"seconds": float(np.sum(seconds)), "share": float(np.sum(seconds)) / total,
                             "median_per_generation": float(np.median(seconds))}
    covered = sum(p["seconds"] for p in phases.values())
    phases["other"] = {"seconds": total - covered, "share": (total - covered) / total,
                       "median_per_generation": float(np.median([r["time_generation"] - sum(
                           r.get(f"time_{p}", 0.0) for p in PHASES) for r in rows]))}
    busy = {"evaluators": ("evaluate",), "learner": ("vary", "learn", "train")}
    idle = {name: 1.0 - sum(phases.get(p, {"share": 0.0})["share"] for p in parts) for name, parts in busy.items()}
    return {"pipeline": pipeline, "generations": len(rows), "evaluations": rows[-1]["evaluations"], "seconds": total,
            "evaluations_per_s": rows[-1]["evaluations"] / total, "phases": phases, "idle_share": idle,
            "staleness": {"p50": 0.0, "max": 0.0}}  # sync: made from the generation's own archive and learner


def format_profile(result: dict) -> str:
    lines = [f"{result['pipeline']}: {result['generations']} generations, {result['evaluations']:,} evaluations in "
             f"{result['seconds']:.1f} s ({result['evaluations_per_s']:.1f} evaluations/s)", "",
             f"{'phase':<12}{'seconds':>10}{'share':>8}{'median/gen':>12}"]
    for phase, p in result["phases"].items():
        lines.append(f"{phase:<12}{p['seconds']:>10.2f}{100 * p['share']:>7.1f}%{p['median_per_generation']:>11.3f}s")
    lines.append("")
    lines.append("idle: " + ", ".join(f"{name} {100 * share:.1f}%" for name, share in result["idle_share"].items()))
    s = result["staleness"]
    lines.append(f"staleness (generations): p50 {s['p50']:g}, max {s['max']:g}")
    return "\n".join(lines)


def command(args: argparse.Namespace) -> int:
    """`gacqd profile` (its arguments: services.cli); returns the exit code."""
    from services.run.coordinator import RunDirectory

    try:
        run = RunDirectory(args.run_dir)
        config, _ = run.open()
        result = profile(run.rows(), config.pipeline)
    except (ValueError, OSError) as err:
        print(f"gacqd profile: {err}", file=sys.stderr)
        return 1
    print(json.dumps(result, indent=2) if args.json else format_profile(result))
    return 0
