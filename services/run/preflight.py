"""The checks a run makes before it starts anything: the pipeline against `--address` (and a Ray cluster there),
the run directory, the archive's address, token and TLS, and the archive's settings against the run's (one
`Info` call, or the embedded archive's metadata on a resume). Each refusal is one line and exit code 2
(`CommandError`), in about a second: this module imports no JAX, MuJoCo or Ray (tests/test_cli.py times it)."""

from __future__ import annotations

import os
import socket

from archive_store.store import ArchiveStore
from services.archive import stores
from services.common.arguments import CommandError
from services.common.config import RunConfig
from services.run.budget import budget_reached
from services.run.pipelines import pipeline_of
from services.run.run_dir import RunDirectory

INFO_TIMEOUT_S = 5.0  # the one Info call's deadline: an archive that answers answers in milliseconds
RAY_CONNECT_TIMEOUT_S = 1.5  # reaching a Ray cluster's head: a head that listens accepts in milliseconds


def check(config: RunConfig, run: RunDirectory, resume: bool = False, address: str | None = None,
          archive: str | None = None, token: str | None = None, tls: bool | str | None = None) -> None:
    """CommandError (code 2) or RunDirectoryError for the first thing that would stop this run once started,
    else None."""
    if pipeline_of(config).in_process and address:
        _refuse(f"pipeline {config.pipeline!r} runs in this process on its one device and uses no Ray cluster: "
                "leave out --address, or choose pipeline=sync to spread a run over one")
    if address and address != "auto":
        check_ray(address)
    if resume:  # a RunDirectoryError where the folder is not a run (exit code 2 too)
        run.open()
        problem = resume_problem(run, config)
        if problem:
            _refuse(problem)
    else:
        run.check_new()
    if archive:
        _check_served(config, archive, token, tls)
    elif resume and run.remote_archive:  # its elites are there: an embedded archive would start empty
        _refuse(f"{run.path} used the archive service at {run.remote_archive}: resume it with --archive "
                f"{run.remote_archive} (and that service's --token / --tls)")
    elif resume and ArchiveStore.exists(run.archive):
        problem = stores.mismatch(ArchiveStore.read_info(run.archive), config)
        if problem:
            _refuse(f"the archive in {run.archive} {problem}")
    elif token is not None or tls:
        _refuse("--token and --tls go with --archive HOST:PORT (a run without it serves its own archive)")


def resume_problem(run: RunDirectory, config: RunConfig) -> str | None:
    """Why resuming `run` with `config` would do nothing (its budget is used up at the checkpoint it would
    continue from), or None; read from its files alone, before any service starts."""
    at = run.checkpoint_counters()
    reason = at and budget_reached(config, at["generation"], at["evaluations"], at["elapsed"])
    if not reason:
        return None
    return (f"{run.path} has finished: {reason} is reached ({at['generation']:,} generations, "
            f"{at['evaluations']:,} evaluations). Give a larger budget to go on: gacqd resume {run.path} "
            "--generations N (or --evaluations N, --time-limit T)")


def check_ray(address: str) -> None:
    """A Ray cluster's address (its GCS, HOST:PORT, or ray://HOST:PORT for Ray Client) must accept a connection
    within RAY_CONNECT_TIMEOUT_S: Ray itself would retry it for minutes."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        _refuse(f"--address {address!r}: give a Ray cluster's HOST:PORT (its head's GCS, 6379 by default), "
                "ray://HOST:PORT or auto")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=RAY_CONNECT_TIMEOUT_S).close()
    except OSError as err:
        _refuse(f"no Ray cluster answers at {address} ({err.strerror or type(err).__name__}): start one with "
                "`ray start --head`, or give its head's address")


def _check_served(config: RunConfig, address: str, token: str | None, tls: bool | str | None) -> None:
    """The served archive answers `Info` to this token over this transport, and suits the run."""
    import grpc

    from services.archive.client import ArchiveClient

    if token == "":
        _refuse("--token must not be empty (leave it out for an archive service without a token)")
    if isinstance(tls, str) and not os.path.isfile(tls):
        _refuse(f"--tls-ca {tls}: no such file (the PEM certificate the archive service's is signed by)")
    try:
        with ArchiveClient(address, token=token, tls=tls, timeout=INFO_TIMEOUT_S, retries=0) as client:
            info = client.info()
    except grpc.RpcError as err:
        code, details = err.code(), err.details()
        if code in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
            _refuse(f"the archive service at {address} refused this run's token ({details}): give its --token")
        if code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED):
            _refuse(f"no archive service answers at {address} ({details}); start one with `gacqd archive serve`, "
                    "or check --archive (and --tls / --tls-ca, where it serves TLS)")
        _refuse(f"the archive service at {address} answered {code.name}: {details}")
    problem = stores.mismatch(info, config)
    if problem:
        _refuse(f"the archive at {address} {problem}: give an archive made for this config, or a new one")


def _refuse(message: str):
    raise CommandError(message, code=2)
