"""The `gacqd` command line.

Building the parser imports nothing heavy (`gacqd --help` answers at once); each subcommand imports
what it needs when it runs.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time

from evaluators.task_specs import TASKS

DEFAULT_PRESET = "pga-me-td3"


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
    from services.run.runtime import connect_ray, start_local_ray

    if args.stochastic and args.policy_head != "gaussian":
        raise SystemExit("gacqd evaluate: --stochastic samples Gaussian-head actions: add --policy-head gaussian")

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


def _archive_serve(args: argparse.Namespace) -> int:
    import logging

    from archive_store.store import ArchiveStore
    from services.archive.server import ArchiveServer, serve_forever
    from services.run import config as cfg
    from services.run.session import archive_mismatch, open_archive_store

    if args.token == "":
        raise SystemExit("gacqd archive serve: --token must not be empty (leave it out to serve without a token)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    overrides = list(args.set)
    for flag, key in (("grid", "archive.grid"), ("cvt", "archive.cvt_cells"), ("seed", "archive.cvt_seed"),
                      ("episode_length", "task.episode_length")):
        value = getattr(args, flag)
        if value is not None:
            overrides.append(f'{key}="{value}"' if flag == "grid" else f"{key}={value}")
    try:
        config = cfg.resolve(args.preset or DEFAULT_PRESET, overrides, task=args.task)
    except cfg.ConfigError as err:
        raise SystemExit(f"gacqd archive serve: {err}") from None
    problem = exposure_problem(args.host, bool(args.token), bool(args.tls_cert or args.tls_key), args.insecure)
    if problem:
        raise SystemExit(f"gacqd archive serve: {problem}")
    described = bool(args.preset or args.task or args.set or args.episode_length)
    if ArchiveStore.exists(args.dir):
        store = ArchiveStore(args.dir)
        problem = archive_mismatch(store.info, config) if described else None
        if problem:
            store.close()
            raise SystemExit(f"gacqd archive serve: {args.dir} {problem}")
        if args.grid or args.cvt:
            _log("ignoring --grid/--cvt: an existing archive keeps its tessellation")
        _log(f"recovered {store.archive.num_elites} elites of {store.info.get('task')} from {args.dir} "
             f"(seq {store.seq}, {store.replayed} journal records replayed)")
    else:
        store = open_archive_store(config, args.dir)
        t = store.archive.tessellation
        _log(f"created an archive for {config.preset} on {config.task.name} (T={config.task.episode_length}) in "
             f"{args.dir}: {t.num_cells} cells ({t.kind}), policy {list(config.policy_spec.hidden_sizes)} "
             f"{config.policy_spec.head}{', evaluated stochastically' if config.stochastic_evaluation else ''}")
    tls = None
    if args.tls_cert or args.tls_key:
        if not (args.tls_cert and args.tls_key):
            raise SystemExit("gacqd: --tls-cert and --tls-key go together")
        with open(args.tls_cert, "rb") as c, open(args.tls_key, "rb") as k:
            tls = (c.read(), k.read())
    server = ArchiveServer(store, args.host, args.port, token=args.token, tls=tls, max_streams=args.max_streams)
    _log(f"archive service listening on {server.address} ({'TLS' if tls else 'plaintext'}, "
         f"{'token required' if args.token else 'no token'}); SIGTERM drains, snapshots and exits")
    print(f"listening {server.address}", flush=True)
    serve_forever(server)
    return 0


def _archive_client(args: argparse.Namespace):
    from services.archive.client import ArchiveClient

    return ArchiveClient(args.address, token=args.token, tls=args.tls_ca or (True if args.tls else None))


def _jsonable(obj):
    import numpy as np

    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and obj != obj:
        return None
    return obj


def _archive_read(args: argparse.Namespace) -> int:
    with _archive_client(args) as client:
        if args.archive_command == "info":
            info = client.info()
            if not args.full and info["tessellation"]["kind"] == "cvt":
                info["tessellation"] = {**info["tessellation"], "centroids": f"[{info['num_cells']} x "
                                        f"{info['descriptor_size']}] (--full to print)"}
            print(json.dumps(_jsonable(info), indent=2))
        elif args.archive_command == "metrics":
            print(json.dumps(client.metrics(), indent=2))
        elif args.archive_command == "query":
            box = (args.box_low, args.box_high) if args.box_low is not None else None
            rows = client.query(cells=args.cells, nearest=args.nearest, k=args.k, top=args.top, box=box,
                                genotypes=args.genotypes, limit=args.limit)
            print(json.dumps(_jsonable(rows)))
        elif args.archive_command == "export":
            info = client.info()
            rows = client.query(box=tuple(info["descriptor_bounds"]), limit=info["num_cells"])
            _write_table(rows, info, args.out)
            _log(f"wrote {len(rows['cells'])} elites to {args.out}")
        else:
            from services.archive.plot import plot_served_archive

            _, n = plot_served_archive(client, args.out, client.info()["task"])
            _log(f"wrote {args.out} ({n} elites)")
    return 0


def _write_table(rows: dict, info: dict, path: str) -> None:
    import csv

    from archive_store.archive import table_of

    columns = ["cell", "id", "fitness", *[f"d{j}" for j in range(info["descriptor_size"])], "generation",
               "origin", "parent_0", "parent_1", "inserted_at", "eval_key_0", "eval_key_1", "eval_slot", "eval_batch"]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(table_of(rows))


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated numbers, got {text!r}") from None


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated integers, got {text!r}") from None


def _run(args: argparse.Namespace) -> int:
    from services.run import config as cfg

    if args.list_presets:
        for name in cfg.preset_names():
            print(f"{name:24s} {cfg.load_preset(name).description}")
        return 0
    if not args.preset:
        raise SystemExit("gacqd run: give --preset (see --list-presets)")
    overrides = list(args.set)
    for flag, key in (("generations", "budget.generations"), ("evaluations", "budget.evaluations"),
                      ("time_limit", "budget.time_limit"), ("seed", "seed")):
        value = getattr(args, flag)
        if value is not None:
            overrides.append(f"{key}={value}" if flag != "time_limit" else f'{key}="{value}"')
    if args.generations is not None and args.evaluations is None:
        overrides.append("budget.evaluations=0")  # --generations alone: exactly that many
    if args.deterministic:
        overrides.append("evaluation.stochastic=false")
    try:
        config = cfg.resolve(args.preset, overrides, task=args.task)
    except cfg.ConfigError as err:
        raise SystemExit(f"gacqd run: {err}") from None
    if args.show_config:
        print(cfg.to_toml(config), end="")
        return 0
    from services.run.session import default_run_dir, execute

    run_dir = args.run_dir or default_run_dir(config)
    _service_logging()
    _log(f"gacqd run: {config.preset} on {config.task.name} (T={config.task.episode_length}, B={config.batch_size})"
         f" -> {run_dir}")
    return _report(execute(config, run_dir, address=args.address, archive=args.archive, token=args.token,
                           tls=_client_tls(args), quiet=args.quiet))


def _resume(args: argparse.Namespace) -> int:
    from services.run.coordinator import RunDirectory
    from services.run.session import execute

    config, _ = RunDirectory(args.run_dir).open()
    _service_logging()
    _log(f"gacqd resume: {config.preset} on {config.task.name} <- {args.run_dir}")
    return _report(execute(config, args.run_dir, resume=True, address=args.address, archive=args.archive,
                           token=args.token, tls=_client_tls(args), quiet=args.quiet))


def _client_tls(args: argparse.Namespace) -> bool | str | None:
    """The archive client's TLS from --tls / --tls-ca: None (plaintext), True (system roots) or a PEM path."""
    return args.tls_ca or (True if args.tls else None)


def _service_logging() -> None:
    """The run's own messages (placement, resume point, checkpoints) on stderr, Ray's left as they are."""
    import logging

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("gacqd: %(message)s"))
    logger = logging.getLogger("gacqd")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False


def _report(summary: dict) -> int:
    best = summary["max_fitness"]
    print(f"done ({summary['stopped_by']}): {summary['generations']} generations, {summary['evaluations']:,} "
          f"evaluations, QD-score {summary['qd_score']:,.1f}, coverage {summary['coverage']:.1f}%, max fitness "
          f"{'-' if best is None else f'{best:.2f}'}")
    print(f"results: {summary['run_dir']}  (metrics: {summary['metrics']})")
    print("plots:   " + "\n         ".join(summary["plots"]))
    return 0


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _lazy(target: str):
    """A subcommand handler `module:function`, imported when the subcommand runs."""
    module, _, name = target.partition(":")
    return lambda args: getattr(importlib.import_module(module), name)(args)


def build_parser() -> argparse.ArgumentParser:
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

    archive = sub.add_parser("archive", help="the archive service: serve it, or query one").add_subparsers(
        dest="archive_command", required=True)
    p = archive.add_parser("serve", help="serve a durable archive over gRPC (SIGTERM drains and snapshots)",
                           description="Serve a durable archive over gRPC. A new DIR gets an archive made for a "
                           "run config (a preset, --task and --set, as `gacqd run` takes them: its tessellation, "
                           "episode length, policy definition and action sampling), so that `gacqd run` of that "
                           "config can use it with --archive; an existing DIR is recovered as it is.")
    p.add_argument("--dir", required=True, help="archive directory (created, or recovered if it exists)")
    p.add_argument("--preset", default=None, help=f"the run config the archive is for (default {DEFAULT_PRESET})")
    p.add_argument("--task", default=None, choices=list(TASKS), help="task.name (default: the preset's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, as for `gacqd run` (e.g. learner.actor_critic.policy_hidden=[128, 128])")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default: loopback only)")
    p.add_argument("--port", type=int, default=50051, help="port (0: any free one)")
    p.add_argument("--token", default=None, help="bearer token clients must send")
    p.add_argument("--tls-cert", default=None, help="PEM certificate (with --tls-key: serve TLS)")
    p.add_argument("--tls-key", default=None)
    p.add_argument("--insecure", action="store_true",
                   help="allow a non-loopback --host with neither --token nor TLS (anyone who can reach it may write)")
    p.add_argument("--max-streams", type=int, default=None,
                   help="open Watch streams at most (default: half the 16 worker threads, so unary calls are served)")
    shape = p.add_mutually_exclusive_group()
    shape.add_argument("--grid", default=None, help="archive.grid: cells per dimension, e.g. 10x10x10x10 (or 10)")
    shape.add_argument("--cvt", type=_positive_int, default=None, help="archive.cvt_cells (default 1024)")
    p.add_argument("--seed", type=int, default=None, help="archive.cvt_seed: seed of the CVT's k-means")
    p.add_argument("--episode-length", type=_positive_int, default=None, help="task.episode_length (T)")
    p.set_defaults(func=_archive_serve)
    for name, help_text in (("info", "the archive's task, sizes, tessellation and policy definition"),
                            ("metrics", "QD-score, coverage, max and mean fitness, number of elites"),
                            ("query", "elites by cells, nearest to a descriptor, top-k or in a box (JSON)"),
                            ("export", "all elites as a CSV table"),
                            ("plot", "a PNG heatmap of the archive")):
        p = archive.add_parser(name, help=help_text)
        p.add_argument("--address", required=True, help="HOST:PORT of the archive service")
        p.add_argument("--token", default=None)
        p.add_argument("--tls", action="store_true", help="use TLS with the system's roots")
        p.add_argument("--tls-ca", default=None, help="use TLS trusting this PEM certificate")
        p.set_defaults(func=_archive_read)
        if name == "info":
            p.add_argument("--full", action="store_true", help="print the CVT centroids too")
        if name == "query":
            p.add_argument("--cells", type=_ints, default=None, help="comma-separated cell ids")
            p.add_argument("--nearest", type=_floats, default=None, help="descriptor d1,d2,... (with --k)")
            p.add_argument("--k", type=_positive_int, default=1)
            p.add_argument("--top", type=_positive_int, default=None, help="the k fittest elites")
            p.add_argument("--box-low", type=_floats, default=None, help="with --box-high: a descriptor box")
            p.add_argument("--box-high", type=_floats, default=None)
            p.add_argument("--genotypes", action="store_true")
            p.add_argument("--limit", type=_positive_int, default=None)
        if name in ("export", "plot"):
            p.add_argument("--out", required=True, help="output file (.csv for export, .png for plot)")

    p = sub.add_parser("run", help="a QD-RL run of a preset (local Ray and archive unless given addresses)")
    p.add_argument("--preset", default=None, help="see --list-presets")
    p.add_argument("--list-presets", action="store_true", help="list the presets and exit")
    p.add_argument("--task", default=None, choices=list(TASKS))
    budget = p.add_argument_group("budget (the first limit reached stops the run)")
    budget.add_argument("--generations", type=_positive_int, default=None)
    budget.add_argument("--evaluations", type=_positive_int, default=None)
    budget.add_argument("--time-limit", default=None, help="wall-clock limit, e.g. 21h, 90m, 1h30m")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field by its dotted name, e.g. task.episode_length=10 (repeatable)")
    p.add_argument("--deterministic", action="store_true",
                   help="evaluate Gaussian-head (SAC, DroQ) policies by their mean action")
    p.add_argument("--show-config", action="store_true", help="print the resolved config as TOML and exit")
    p.add_argument("--run-dir", default=None, help="where results go (default: runs/PRESET_TASK_sSEED_TIME)")
    _service_arguments(p)
    p.set_defaults(func=_run)

    p = sub.add_parser("resume", help="continue a run from its last checkpoint, with the same config")
    p.add_argument("run_dir", metavar="RUN_DIR")
    _service_arguments(p)
    p.set_defaults(func=_resume)

    metrics = ("qd_score", "coverage", "max_fitness")
    p = sub.add_parser(
        "compare", help="compare runs: final-value statistics, rank-sum tests and learning curves",
        description="Group run directories by (preset, task, episode length); report the median and quartiles "
                    "of the final values, Wilcoxon rank-sum tests between the presets of each task and episode "
                    "length (Bonferroni-corrected), and plot median/interquartile curves against evaluations and "
                    "wall-clock time.")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories (config.toml + metrics.jsonl)")
    p.add_argument("--out", default="compare", help="directory for the PNGs and compare.json (default: ./compare)")
    p.add_argument("--metrics", nargs="+", default=list(metrics), metavar="METRIC",
                   help=f"metrics.jsonl keys to compare (default: {' '.join(metrics)}); give it after the run "
                        "directories")
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of tables")
    p.set_defaults(func=_lazy("services.run.compare:command"))

    p = sub.add_parser("profile", help="where a run's time went: seconds per phase, idle services, staleness",
                       description="From a run's metrics rows: the seconds of each phase of its generations (total, "
                                   "share, median per generation), how much of the run each service idled, the "
                                   "evaluations per second, and the staleness of its offspring.")
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_lazy("services.run.profile:command"))

    p = sub.add_parser("replay", help="roll out one elite of an archive; print its return and descriptor, "
                       "optionally render a GIF",
                       description="Roll out one elite (the best by default) of a run's archive or of an archive "
                       "service as it was evaluated (its own key, in its own slot of a batch of the same size: the "
                       "stored fitness and descriptor again, exactly), print its return and descriptor next to the "
                       "stored ones, and optionally render the episode to a GIF (needs an OpenGL context: "
                       "EGL/OSMesa).")
    p.add_argument("run_dir", nargs="?", default=None, metavar="RUN_DIR",
                   help="a run directory (its archive/ store) or an archive directory; or use --archive")
    p.add_argument("--archive", dest="address", default=None, metavar="HOST:PORT",
                   help="an archive service instead of a run directory")
    p.add_argument("--token", default=None, help="bearer token of the archive service")
    p.add_argument("--tls", action="store_true", help="use TLS with the system's roots")
    p.add_argument("--tls-ca", default=None, help="use TLS trusting this PEM certificate")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--cell", type=int, default=None, help="the elite of this cell")
    which.add_argument("--best", action="store_true", help="the fittest elite (the default)")
    which.add_argument("--near", type=_floats, default=None, metavar="d1,d2,...",
                       help="the elite whose descriptor is nearest to this one")
    p.add_argument("--seed", type=int, default=None,
                   help="replay another episode, under key jax.random.PRNGKey(SEED) (default: the elite's own)")
    p.add_argument("--episode-length", type=_positive_int, default=None, help="T (default: the archive's)")
    sampling = p.add_mutually_exclusive_group()
    sampling.add_argument("--stochastic", dest="stochastic", action="store_true", default=None,
                          help="sample actions (Gaussian-head policies; default: as the archive evaluated them)")
    sampling.add_argument("--deterministic", dest="stochastic", action="store_false",
                          help="take the mean action")
    p.add_argument("--video", default=None, metavar="PATH.gif", help="render the episode to this GIF")
    p.add_argument("--width", type=_positive_int, default=320)
    p.add_argument("--height", type=_positive_int, default=240)
    p.add_argument("--fps", type=float, default=None, help="GIF frame rate (default: real time)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_lazy("services.run.playback:command"))
    return parser


def _service_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--archive", default=None, metavar="HOST:PORT",
                   help="a running archive service (default: one embedded in the run directory)")
    p.add_argument("--token", default=None, help="bearer token of the archive service")
    p.add_argument("--tls", action="store_true", help="reach the archive service over TLS with the system's roots")
    p.add_argument("--tls-ca", default=None, help="reach the archive service over TLS trusting this PEM certificate")
    p.add_argument("--quiet", action="store_true", help="plain log lines instead of the live progress line")


def exposure_problem(host: str, token: bool, tls: bool, insecure: bool) -> str | None:
    """Why serving on `host` would be unsafe, or None: beyond loopback a token or TLS is needed, or --insecure."""
    import ipaddress

    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve beyond loopback
        loopback = False
    if loopback or token or tls or insecure:
        return None
    return (f"--host {host} is reachable beyond this machine, and with neither --token nor --tls-cert/--tls-key "
            "anyone who can reach it may read and write the archive: give a token or TLS, or --insecure")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    from services.run.runtime import use_compilation_cache

    args = build_parser().parse_args(argv)
    use_compilation_cache()  # before any subcommand imports JAX: the driver and its Ray workers share it
    try:
        return args.func(args)
    except KeyboardInterrupt:
        return 130
    except Exception as err:
        import grpc

        if isinstance(err, grpc.RpcError):  # a remote service's answer: say it in one line
            print(f"gacqd: {getattr(args, 'address', '')}: {err.code().name}: {err.details()}", file=sys.stderr)
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())
