"""`gacqd profile RUN_DIR`: where a run's time went, per phase of its generations, from its metrics rows.

Each row has the generation's wall-clock seconds (`time_generation`) and its phases' (`time_select`,
`time_vary`, `time_train`, `time_evaluate`, `time_insert`, `time_learn`, `time_checkpoint`); what the phases
do not cover is the driver's own bookkeeping.

`sync`: the phases run one after another, so each service idles while the others work: the evaluators
outside `evaluate`, the learner outside `vary` and `learn` (single-policy: outside `train`). Offspring are
made from the archive and learner of their own generation, so their staleness is 0.

`tick`: one program on the device does all of a stretch of the loop; `evaluate` is the time the host waited
for a tick's report, `insert` and `checkpoint` its own work beside the device's. The slots' occupancy and the
staleness come from the rows, as for `async`.

`async`: the services work at once, and a phase is the time the driver waited for it (`evaluate`: for
the workers' chunks, `vary`: for PG offspring, `learn`: for a learner that fell behind). What the services
did comes from the rows' own counts: the evaluators' slot occupancy (steps of episodes over slot-steps
advanced), the learner's busy share (train() seconds over wall-clock), and the staleness of every inserted
offspring (the rows' counts per staleness value, of the archive and of the learner state they were made from).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from services.run import metrics as M


def profile(rows: list[dict], pipeline: str = "sync") -> dict:
    """Seconds per phase (total, share of the run's, median per generation), the services' idle shares,
    the run's rate, and the staleness distribution, from a run's metrics rows."""
    if pipeline not in ("sync", "tick", "async"):
        raise ValueError(f"pipeline must be 'sync', 'tick' or 'async', got {pipeline!r}")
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
        # made from the generation's own archive and learner
        result["staleness"] = {"archive": {"p50": 0.0, "max": 0.0}, "learner": {"p50": 0.0, "max": 0.0}}
        return result
    env_steps = sum(r[M.ENV_STEPS] for r in rows)
    slot_steps = sum(r[M.ENV_STEPS] / r[M.SLOT_OCCUPANCY] for r in rows if r.get(M.SLOT_OCCUPANCY))
    learner_seconds = sum(r[M.LEARNER_BUSY] * r[M.TIME_GENERATION] for r in rows if r.get(M.LEARNER_BUSY) is not None)
    result["idle_share"] = {"evaluator_slots": 1.0 - env_steps / slot_steps if slot_steps else 1.0}
    if pipeline == "async":  # the tick's learner works inside the tick's program
        result["idle_share"]["learner"] = 1.0 - learner_seconds / total
    result["staleness"] = {part: staleness(rows, key) for part, key in (("archive", M.STALENESS_ARCHIVE),
                                                                        ("learner", M.STALENESS_LEARNER))}
    return result


def staleness(rows: list[dict], key: str) -> dict:
    """p50 and max of the staleness counts summed over the rows (`key`: counts per staleness value)."""
    counts = np.zeros(max((len(r.get(key, [])) for r in rows), default=0), np.int64)
    for r in rows:
        row = np.asarray(r.get(key, []), np.int64)
        counts[:len(row)] += row
    if not counts.sum():
        return {"p50": 0.0, "max": 0.0}
    values = np.repeat(np.arange(len(counts)), counts)
    return {"p50": float(np.median(values)), "max": float(values.max())}


def format_profile(result: dict) -> str:
    lines = [f"{result['pipeline']}: {result['generations']} generations, {result['evaluations']:,} evaluations in "
             f"{result['seconds']:.1f} s ({result['evaluations_per_s']:.1f} evaluations/s)", "",
             f"{'phase':<12}{'seconds':>10}{'share':>8}{'median/gen':>12}"]
    for phase, p in result["phases"].items():
        lines.append(f"{phase:<12}{p['seconds']:>10.2f}{100 * p['share']:>7.1f}%{p['median_per_generation']:>11.3f}s")
    lines.append("")
    lines.append("idle: " + ", ".join(f"{name} {100 * share:.1f}%" for name, share in result["idle_share"].items()))
    lines.append("staleness (generations): " + ", ".join(f"{part} p50 {s['p50']:g} max {s['max']:g}"
                                                        for part, s in result["staleness"].items()))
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
