"""The budget plan of docs/REPRODUCTION.md: GPU time per run and per study, from the speeds measured on an H100
(benchmarks/results/evaluators.json, learner.json), at the reduced budget and at the paper's.

    python benchmarks/reproduce/plan.py [--evaluations N] [--seeds S] [--json]

A PGA-ME generation is taken as the fixed rollout of B = 128 policies x T = 1000 steps, plus G loops of the
learner's train() (an actor step and G_critic critic steps each, at the measured rates), plus 0.1 s (a
generation measured 1.75 s at G = 150, 1.65 s of it the rollout); a single-policy baseline as its critic
updates at the measured rate (it steps B = 128 environments per update call).
Each run also compiles on a fresh machine (COMPILE_S).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from studies import CUTD_SECONDS_PER_EVALUATION, EVALUATIONS, Run, studies

RESULTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results")
B, T, OVERHEAD_S = 128, 1000, 0.1
COMPILE_S = {"ant_uni": 60.0, "halfcheetah_uni": 60.0, "humanoid_uni": 100.0}  # rollout + learner, cold
PRESET = {  # algorithm, G, G_critic of the preset (docs/configuration.md)
    "pga-me-td3": ("td3", 5000, 2), "pga-me-sac": ("sac", 5000, 1), "pga-me-droq-reg": ("droq", 5000, 1),
    "pga-me-droq-reg-cutd": ("droq", 5000, 20), "td3": ("td3", None, 1), "sac": ("sac", None, 1),
    "droq": ("droq", None, 20),
}
PAPER_STUDIES = ("baselines", "main", "g_sweep")  # the CrossQ studies' learner at 2048 wide is not measured yet


def measured() -> tuple[dict[str, float], dict[str, dict]]:
    """Rollout seconds of B = 128 per task (halfcheetah, not measured, as ant) and the learner records."""
    with open(os.path.join(RESULTS, "evaluators.json")) as f:
        rollout = {r["task"]: r["pool_seconds"] for r in json.load(f) if r["batch_size"] == B}
    rollout.setdefault("halfcheetah_uni", rollout["ant_uni"])
    with open(os.path.join(RESULTS, "learner.json")) as f:
        learner = {r["algorithm"]: r for r in json.load(f) if r.get("task") == "ant_uni" and not r.get("presample")}
    return rollout, learner


def run_seconds(run: Run, evaluations: int, rollout: dict[str, float], learner: dict[str, dict]) -> float:
    algorithm, loops, critic_steps = PRESET[run.preset]
    for setting in run.settings:
        if setting.startswith("learner.num_loops="):
            loops = int(setting.split("=")[1])
    record = learner[algorithm]
    if loops is None:  # single-policy: T x evaluations / B env-step calls, each B x ratio critic updates
        seconds = evaluations * T * critic_steps / record["critic_steps_per_s"]
    else:
        critic_s = 1 / record["critic_steps_per_s"]  # train_ms was measured at G_critic = 2, G_actor = 1
        actor_s = record["train_ms"]["25000"] / 1000 / 25000 - 2 * critic_s
        loop_s = actor_s + critic_steps * critic_s
        seconds = evaluations / B * (rollout[run.task] + loops * loop_s + OVERHEAD_S)
    if run.seconds is not None:
        seconds = min(seconds, run.seconds)
    return seconds + COMPILE_S[run.task]


def plan(evaluations: int, seeds: int) -> list[dict]:
    rollout, learner = measured()
    rows = []
    cap = CUTD_SECONDS_PER_EVALUATION * evaluations
    for study, runs in studies(evaluations).items():
        if study not in PAPER_STUDIES:
            continue
        runs = [r for r in runs if r.seed < seeds] + [Run(r.preset, r.task, s, r.settings, r.seconds)
                                                      for r in runs if r.seed == 0 for s in range(3, seeds)]
        per_run = {r: run_seconds(Run(r.preset, r.task, r.seed, r.settings, cap if r.seconds else None),
                                  evaluations, rollout, learner) for r in runs}
        rows.append({"study": study, "runs": len(runs), "evaluations_per_run": evaluations, "seeds": seeds,
                     "longest_run_min": max(per_run.values()) / 60, "gpu_hours": sum(per_run.values()) / 3600})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--evaluations", type=int, default=EVALUATIONS)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    rows = plan(args.evaluations, args.seeds)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'study':10} {'runs':>5} {'evals/run':>10} {'longest run (min)':>18} {'GPU hours':>10}")
    for r in rows:
        print(f"{r['study']:10} {r['runs']:>5} {r['evaluations_per_run']:>10,} {r['longest_run_min']:>18.1f} "
              f"{r['gpu_hours']:>10.2f}")
    runs, hours = sum(r["runs"] for r in rows), sum(r["gpu_hours"] for r in rows)
    print(f"{'total':10} {runs:>5} {'':>10} {'':>18} {hours:>10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
