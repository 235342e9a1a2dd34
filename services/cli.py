"""The `gacqd` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time


def _tasks(args: argparse.Namespace) -> int:
    from evaluators.tasks import make_task, task_names

    rows = []
    for name in task_names():
        task = make_task(name)
        rows.append({
            "task": name,
            "obs_size": task.obs_size,
            "action_size": task.action_size,
            "descriptor_size": task.descriptor_size,
            "feet": list(task.spec.feet),
            "episode_length": args.episode_length,
            "terminates": task.spec.terminates,
            "solver": task.solver_settings(),
        })
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title="GAC-QD tasks (MJX, feet-contact descriptors)")
    for col in ("task", "obs", "action", "descriptor", "T", "falls", "dt x frames", "solver"):
        table.add_column(col)
    for r in rows:
        s = r["solver"]
        solver = (f"{s['solver']} {s['iterations']} it, {s['ls_iterations']} ls, "
                  f"eulerdamp {'on' if s['eulerdamp'] else 'off'}, {s['integrator']}, {s['cone']}")
        table.add_row(r["task"], str(r["obs_size"]), str(r["action_size"]), str(r["descriptor_size"]),
                      str(r["episode_length"]), "yes" if r["terminates"] else "no",
                      f"{s['timestep']} x {s['frame_skip']}", solver)
    Console().print(table)
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from services.ray_runtime import connect_ray, start_local_ray

    if args.address:
        connect_ray(args.address, log_to_driver=not args.json)
    else:
        start_local_ray(log_to_driver=not args.json)

    import jax
    import numpy as np

    from evaluators.pool import EvaluatorPool
    from evaluators.rollout import EvaluatorConfig
    from learner.networks import PolicySpec

    config = EvaluatorConfig(task=args.task, episode_length=args.episode_length,
                             policy=PolicySpec(head=args.policy_head), stochastic=args.stochastic)
    pool = EvaluatorPool(config, num_workers=args.workers)
    genotypes_key, eval_key = jax.random.split(jax.random.PRNGKey(args.seed))
    genotypes = np.asarray(pool.evaluator.policy.init_genotypes(genotypes_key, args.batch_size))
    _log(f"compiling the {args.task} rollout for {args.batch_size} policies x {args.episode_length} steps "
               f"on {args.workers} worker(s) (cached after the first time)...")
    compile_s = max(pool.warmup(args.batch_size))
    start = time.perf_counter()
    result = pool.evaluate(genotypes, eval_key)
    seconds = time.perf_counter() - start
    env_steps = args.batch_size * args.episode_length
    report = {
        "task": args.task,
        "batch_size": args.batch_size,
        "episode_length": args.episode_length,
        "seed": args.seed,
        "workers": args.workers,
        "devices": pool.worker_devices(),
        "fitness": result.evaluation.fitness.tolist(),
        "descriptors": result.evaluation.descriptors.tolist(),
        "seconds": seconds,
        "compile_seconds": compile_s,
        "env_steps_per_s": env_steps / seconds,
        "solver": pool.evaluator.task.solver_settings(),
    }
    pool.shutdown()
    if args.json:
        print(json.dumps(report))
        return 0
    fit = result.evaluation.fitness
    print(f"{args.task}: {args.batch_size} random policies x {args.episode_length} steps in {seconds:.3f} s "
          f"({report['env_steps_per_s']:,.0f} env steps/s; compile {compile_s:.1f} s)")
    print(f"fitness: max {fit.max():.3f}  mean {fit.mean():.3f}  min {fit.min():.3f}")
    for i, (f, d) in enumerate(zip(fit, result.evaluation.descriptors)):
        print(f"  policy {i:3d}  fitness {f:9.3f}  descriptor [{', '.join(f'{x:.2f}' for x in d)}]")
    return 0


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def build_parser() -> argparse.ArgumentParser:
    from evaluators.tasks import TASKS

    parser = argparse.ArgumentParser(prog="gacqd", description="Generalized Actor-Critic QD-RL (PGA-ME with "
                                     "TD3 / SAC / DroQ) as distributed services on Ray, MJX and gRPC.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("tasks", help="list the tasks with their sizes and solver settings")
    p.add_argument("--episode-length", type=_positive_int, default=1000, help="episode length T to show")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_tasks)

    p = sub.add_parser("evaluate", help="evaluate random policies through the evaluator pool")
    p.add_argument("--task", required=True, choices=list(TASKS))
    p.add_argument("--batch-size", type=_positive_int, default=8)
    p.add_argument("--episode-length", type=_positive_int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=_positive_int, default=1, help="evaluator workers (Ray actors)")
    p.add_argument("--policy-head", choices=["deterministic", "gaussian"], default="deterministic")
    p.add_argument("--stochastic", action="store_true", help="sample actions of Gaussian-head policies")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_evaluate)
    return parser


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
