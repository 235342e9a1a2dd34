"""The run application's commands (`gacqd run`, `resume`, `playback`, `tasks`, `evaluate`): each takes the
parsed arguments (`services.cli`) and returns the exit code; expected failures are one line on stderr."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from services.common.arguments import CommandError, config_overrides, log_to_stderr, tls_from_args
from services.run import metrics as M


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _report(summary: dict) -> int:
    best = summary[M.MAX_FITNESS]
    print(f"done, {summary['stopped_by']} reached: {summary['generations']:,} generations, "
          f"{summary[M.EVALUATIONS]:,} evaluations, QD-score {summary[M.QD_SCORE]:,.1f}, coverage "
          f"{summary[M.COVERAGE]:.1f}%, max fitness {'-' if best is None else f'{best:.2f}'}")
    print(f"results: {summary['run_dir']}  (metrics: {summary['metrics']})")
    print("plots:   " + "\n         ".join(summary["plots"]))
    return 0


def run(args: argparse.Namespace) -> int:
    from services.common import config as cfg

    if args.list_presets:
        for name in cfg.preset_names():
            print(f"{name:24s} {cfg.load_preset(name).description}")
        return 0
    from services.run.pipelines import resolve

    config = resolve(cfg.resolve(args.preset, config_overrides(args), task=args.task), args.address)
    ignored = cfg.ignored_keys(config, args.set)
    if ignored:
        _log(f"gacqd run: warning: --set {', '.join(ignored)}: never read by a run of {cfg.reader(config)}")
    if args.show_config:
        print(cfg.to_toml(config), end="")
        return 0
    from services import api

    def started(config, run_dir: str) -> None:
        log_to_stderr()
        _log(f"gacqd run: {config.preset} on {config.task.name} (T={config.task.episode_length}, "
             f"B={config.batch_size}) -> {run_dir}")

    run = api.run(config, args.run_dir, address=args.address, archive=args.archive, token=args.token,
                  tls=tls_from_args(args), quiet=args.quiet, on_start=started)
    return _report(run.summary)


def resume(args: argparse.Namespace) -> int:
    from services import api

    budget = config_overrides(args, only=("generations", "evaluations", "time_limit"))

    def started(config, run_dir: str) -> None:
        if budget:
            _log(f"gacqd resume: the budget is now {', '.join(budget)}")
        log_to_stderr()
        _log(f"gacqd resume: {config.preset} on {config.task.name} <- {run_dir}")

    run = api.resume(args.run_dir, generations=args.generations, evaluations=args.evaluations,
                     time_limit=args.time_limit, address=args.address, archive=args.archive, token=args.token,
                     tls=tls_from_args(args), quiet=args.quiet, on_start=started)
    return _report(run.summary)


def tasks(args: argparse.Namespace) -> int:
    from evaluators.tasks import make_task, task_names

    rows = []
    for name in task_names():
        task = make_task(name)
        rows.append({"task": name, "obs_size": task.obs_size, "action_size": task.action_size,
                     "descriptor_size": task.descriptor_size, "feet": list(task.spec.feet),
                     "episode_length": args.episode_length, "terminates": task.spec.terminates,
                     "solver": task.solver_settings()})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title="GAC-QD tasks (MJX, feet-contact descriptors)")
    for col in ("task", "obs", "action", "descriptor", "T", "falls", "dt x frames", "solver"):
        table.add_column(col, no_wrap=col in ("task", "dt x frames"))
    for r in rows:
        s = r["solver"]
        solver = (f"{s['solver']} {s['iterations']} it, {s['ls_iterations']} ls, "
                  f"eulerdamp {'on' if s['eulerdamp'] else 'off'}, {s['integrator']}, {s['cone']}")
        table.add_row(r["task"], str(r["obs_size"]), str(r["action_size"]), str(r["descriptor_size"]),
                      str(r["episode_length"]), "yes" if r["terminates"] else "no",
                      f"{s['timestep']} x {s['frame_skip']}", solver)
    # A pipe or file gets the whole table, not the 80 columns rich assumes when it sees no terminal.
    Console(width=None if sys.stdout.isatty() else 160).print(table)
    return 0


def evaluate(args: argparse.Namespace) -> int:
    from learner.runtime.cluster import connect_ray, start_local_ray
    from services.run.preflight import check_ray

    if args.stochastic and args.policy_head != "gaussian":
        raise CommandError("--stochastic samples Gaussian-head actions: add --policy-head gaussian")
    if args.address:
        if args.address != "auto":
            check_ray(args.address)
        connect_ray(args.address, log_to_driver=not args.json)
    else:
        start_local_ray(log_to_driver=not args.json)

    import jax
    import numpy as np

    from evaluators.evaluation import EvaluatorConfig
    from evaluators.pool import EvaluatorPool
    from evaluators.tasks import make_task
    from learner.config import PolicySpec

    config = EvaluatorConfig(task=args.task, episode_length=args.episode_length,
                             policy=PolicySpec(head=args.policy_head), stochastic=args.stochastic)
    pool = EvaluatorPool(config, num_workers=args.workers)
    genotypes_key, eval_key = jax.random.split(jax.random.PRNGKey(args.seed))
    genotypes = np.asarray(pool.policy.init_genotypes(genotypes_key, args.batch_size))
    _log(f"compiling the {args.task} rollout for {args.batch_size} policies x {args.episode_length} steps "
         f"on {args.workers} worker(s) (cached after the first time)...")
    compile_s = max(pool.warmup(args.batch_size))
    start = time.perf_counter()
    result = pool.evaluate(genotypes, eval_key)
    seconds = time.perf_counter() - start
    report = {"task": args.task, "batch_size": args.batch_size, "episode_length": args.episode_length,
              "seed": args.seed, "workers": args.workers, "devices": pool.worker_devices(),
              "fitness": result.evaluation.fitness.tolist(), "descriptors": result.evaluation.descriptors.tolist(),
              "seconds": seconds, "compile_seconds": compile_s,
              "env_steps_per_s": args.batch_size * args.episode_length / seconds,
              "solver": make_task(config.task, config.solver).solver_settings()}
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


def _vector(values) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in values) + "]"


def playback(args: argparse.Namespace) -> int:
    if (args.run_dir is None) == (args.archive is None):
        raise CommandError("give exactly one source: a RUN_DIR or --archive HOST:PORT", code=2)
    if args.run_dir is not None and not os.path.isdir(args.run_dir):
        raise CommandError(f"{args.run_dir} is not a folder: give a run's folder or an archive's", code=2)
    from services.archive.client import client_from_args
    from services.run.playback import find_elite, play

    client = client_from_args(args) if args.archive is not None else None
    try:
        elite = find_elite(client or args.run_dir, cell=args.cell, best=args.best, near=args.near)
        result = play(elite, seed=args.seed, episode_length=args.episode_length, stochastic=args.stochastic)
    except (ValueError, LookupError, FileNotFoundError, RuntimeError) as err:
        raise CommandError(str(err)) from None
    finally:
        if client is not None:
            client.close()
    video_error = None
    if args.video:
        from services.run.render import render

        try:
            result["video"] = render(elite, args.video, seed=args.seed, episode_length=args.episode_length,
                                     width=args.width, height=args.height, fps=args.fps, stochastic=args.stochastic)
        except (RuntimeError, ValueError) as err:
            video_error = result["video_error"] = str(err)
    if args.json:
        print(json.dumps(result))
    else:
        which = {"archive": f"its own evaluation (slot {result['slot'][0]} of {result['slot'][1]}"
                            f"{', exact' if result['exact'] else ''})",
                 "seed": f"seed {0 if args.seed is None else args.seed} (another episode than the stored one)"}
        print(f"{elite.task}: cell {elite.cell} (elite {elite.id}) from {elite.source}; {which[result['key_from']]}, "
              f"T={result['episode_length']}{', stochastic' if result['stochastic'] else ''}")
        print(f"  return      {result['return']:10.3f}   stored {result['stored_fitness']:10.3f}")
        print(f"  descriptor  {_vector(result['descriptor'])}   stored {_vector(result['stored_descriptor'])}")
        fell = " (fell)" if result["terminated"] else ""
        print(f"  steps alive {result['steps']} of {result['episode_length']}{fell}")
        if "video" in result:
            print(f"  video       {result['video']}")
    if video_error:
        raise CommandError(video_error)
    return 0
