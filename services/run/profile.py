"""`gacqd profile RUN_DIR`: where a run's time went, per phase of its generations, from its metrics rows.

Each row has the generation's wall-clock seconds (`time_generation`) and its phases' (`time_select`,
`time_vary`, `time_train`, `time_evaluate`, `time_insert`, `time_learn`, `time_checkpoint`); what the phases
do not cover is the driver's own bookkeeping.

`sync`: the phases run one after another, so each service idles while the others work: the evaluators
outside `evaluate`, the learner outside `vary` and `learn` (single-policy: outside `train`).

`device`: one program on the device runs the whole generation; `evaluate` is the time the host waited for its
report (the device's time beyond the host's own work, which overlaps the next generation), `insert` and
`checkpoint` the host's work beside the device's.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from services.run import metrics as M


def profile(rows: list[dict], pipeline: str = "sync") -> dict:
    """Seconds per phase (total, share of the run's, median per generation), the services' idle shares (sync)
    and the run's rate, from a run's metrics rows."""
    if pipeline not in ("sync", "device"):
        raise ValueError(f"pipeline must be 'sync' or 'device', got {pipeline!r}")
    if not rows:
        raise ValueError("the run has no metrics rows yet: no generation has finished")
    total = float(sum(r[M.TIME_GENERATION] for r in rows))
    phases = {}
    for phase in M.PHASES:
        seconds = [r[M.phase(phase)] for r in rows if M.phase(phase) in r]
        if seconds:
            phases[phase] = {"seconds": float(np.sum(seconds)), "share": float(np.sum(seconds)) / total,
                             "median_per_generation": float(np.median(seconds))}
    covered = sum(p["seconds"] for p in phases.values())
    phases["other"] = {"seconds": total - covered, "share": (total - covered) / total,
                       "median_per_generation": float(np.median([r[M.TIME_GENERATION] - sum(
                           r.get(M.phase(p), 0.0) for p in M.PHASES) for r in rows]))}
    evaluations = rows[-1][M.EVALUATIONS]
    result = {"pipeline": pipeline, "generations": len(rows), "evaluations": evaluations,
              "seconds": total, "evaluations_per_s": evaluations / total, "phases": phases}
    if pipeline == "sync":
        busy = {"evaluators": ("evaluate",), "learner": ("vary", "learn", "train")}
        result["idle_share"] = {name: 1.0 - sum(phases.get(p, {"share": 0.0})["share"] for p in parts)
                                for name, parts in busy.items()}
    return result


def format_profile(result: dict) -> str:
    lines = [f"{result['pipeline']}: {result['generations']} generations, {result['evaluations']:,} evaluations in "
             f"{result['seconds']:.1f} s ({result['evaluations_per_s']:.1f} evaluations/s)", "",
             f"{'phase':<12}{'seconds':>10}{'share':>8}{'median/gen':>12}"]
    for phase, p in result["phases"].items():
        lines.append(f"{phase:<12}{p['seconds']:>10.2f}{100 * p['share']:>7.1f}%{p['median_per_generation']:>11.3f}s")
    if "idle_share" in result:
        idle = ", ".join(f"{name} {100 * share:.1f}%" for name, share in result["idle_share"].items())
        lines += ["", f"idle: {idle}"]
    return "\n".join(lines)


def command(args: argparse.Namespace) -> int:
    """`gacqd profile` (its arguments: services.cli); returns the exit code."""
    from services.run.run_dir import RunDirectory

    try:
        run = RunDirectory(args.run_dir)
        config, _ = run.open()
        result = profile(run.rows(), config.pipeline)
    except (ValueError, OSError) as err:
        print(f"gacqd profile: {err}", file=sys.stderr)
        return 1
    print(json.dumps(result, indent=2) if args.json else format_profile(result))
    return 0
