"""The archive service's commands: `gacqd archive serve` and the reads of a running service (`info`,
`metrics`, `query`, `export`, `plot`). Each takes the parsed arguments (`services.cli`) and returns the exit
code; expected failures are one line on stderr."""

from __future__ import annotations

import argparse
import json
import sys

from archive_store.serialization import jsonable
from services.archive.client import client_from_args
from services.common.arguments import CommandError, check_listen, config_overrides, log_to_stderr


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def serve(args: argparse.Namespace) -> int:
    """Bind the port first, then open (recover or create) the store, so a port in use leaves nothing behind.
    Loads no JAX or MuJoCo (`services.archive.stores`): it listens within a second."""
    import os

    os.environ.setdefault("GRPC_VERBOSITY", "NONE")  # gRPC's core would log a refused bind again, unasked

    from archive_store.store import ArchiveStore
    from services.archive import stores
    from services.archive.server import ArchiveServer, serve_forever
    from services.common import config as cfg

    check_listen(args, "--token", "read and write the archive")
    if os.path.exists(args.dir) and not os.path.isdir(args.dir):
        raise CommandError(f"--dir {args.dir} is a file, not a folder: give the archive's folder (made if missing)",
                           code=2)
    config = cfg.resolve(args.preset or cfg.DEFAULT_PRESET, config_overrides(args), task=args.task)
    described = bool(args.preset or args.task or args.set or args.episode_length or args.seed is not None)
    existed = ArchiveStore.exists(args.dir)
    tls = None
    if args.tls_cert:
        with open(args.tls_cert, "rb") as c, open(args.tls_key, "rb") as k:
            tls = (c.read(), k.read())
    log_to_stderr("%(asctime)s %(name)s %(message)s")
    try:
        server = ArchiveServer(lambda: stores.open_store(config, args.dir, check=described), args.host, args.port,
                               token=args.token, tls=tls, max_streams=args.max_streams)
    except ValueError as err:  # the existing archive does not suit the config given
        raise CommandError(str(err), code=2) from None
    store = server.service.store
    if existed:
        if args.grid or args.cvt:
            _log("ignoring --grid/--cvt: an existing archive keeps its tessellation")
        _log(f"recovered {store.archive.num_elites} elites of {store.info.get('task')} from {args.dir} "
             f"(seq {store.seq}, {store.replayed} journal records replayed)")
    else:
        t, policy = store.archive.tessellation, config.policy_spec
        _log(f"created an archive for {config.preset} on {config.task.name} (T={config.task.episode_length}) in "
             f"{args.dir}: {t.num_cells} cells ({t.kind}), policy {list(policy.hidden_sizes)} {policy.activation} "
             f"{policy.head}{', evaluated stochastically' if config.stochastic_evaluation else ''}, start "
             f"{config.task.start}")
    _log(f"archive service listening on {server.address} ({'TLS' if tls else 'plaintext'}, "
         f"{'token required' if args.token else 'no token'}); SIGTERM drains, snapshots and exits")
    print(f"listening {server.address}", flush=True)
    serve_forever(server)
    return 0


def _check_query(args: argparse.Namespace) -> None:
    """A query's selector, checked before anything connects: exactly one, a box with both corners."""
    if (args.box_low is None) != (args.box_high is None):
        raise CommandError(f"--{'box-high' if args.box_low is None else 'box-low'} needs "
                           f"--{'box-low' if args.box_low is None else 'box-high'} (the box's two corners)", code=2)
    if sum(x is not None for x in (args.cells, args.nearest, args.top, args.box_low)) != 1:
        raise CommandError("give exactly one of --cells, --nearest, --top or --box-low with --box-high", code=2)


def read(args: argparse.Namespace) -> int:
    """`gacqd archive info | metrics | query | export | plot` of a running service."""
    if args.archive_command == "query":
        _check_query(args)
    with client_from_args(args) as client:
        if args.archive_command == "info":
            info = client.info()
            if not args.full and info["tessellation"]["kind"] == "cvt":
                info["tessellation"] = {**info["tessellation"], "centroids": f"[{info['num_cells']} x "
                                        f"{info['descriptor_size']}] (--full to print)"}
            print(json.dumps(jsonable(info), indent=2))
        elif args.archive_command == "metrics":
            print(json.dumps(client.metrics(), indent=2))
        elif args.archive_command == "query":
            box = (args.box_low, args.box_high) if args.box_low is not None else None
            rows = client.query(cells=args.cells, nearest=args.nearest, k=args.k, top=args.top, box=box,
                                genotypes=args.genotypes, limit=args.limit)
            print(json.dumps(jsonable(rows)))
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
