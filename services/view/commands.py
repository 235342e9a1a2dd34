"""`gacqd view RUN_DIR | --archive HOST:PORT`: serve the live page of a run or an archive service."""

from __future__ import annotations

import argparse
import socket
import sys

from services.common.arguments import CommandError, check_listen


def playback_command(args: argparse.Namespace) -> str:
    """The `gacqd playback` of an elite of the archive service the view shows (the token left for the user)."""
    access = [f"--archive {args.archive}"] + (["--token TOKEN"] if args.token else []) + \
        (["--tls"] if args.tls else []) + ([f"--tls-ca {args.tls_ca}"] if args.tls_ca else [])
    return "gacqd playback " + " ".join(access)


def view(args: argparse.Namespace) -> int:
    from services.archive.client import client_from_args
    from services.run.run_dir import RunDirectory
    from services.view.server import RunSource, ServiceSource, serve

    if args.run_dir is None and args.archive is None:
        raise CommandError("give a RUN_DIR, an --archive HOST:PORT, or both (a run and the service it used)", code=2)
    check_listen(args, "--view-token", "see the run and its archive")
    ssl_context = None
    if args.tls_cert:
        import ssl

        ssl_context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        ssl_context.load_cert_chain(args.tls_cert, args.tls_key)
    client = client_from_args(args) if args.archive else None
    if args.run_dir is not None:
        RunDirectory(args.run_dir).open()  # a RunDirectoryError here names what the folder is
        source = RunSource(args.run_dir, client, playback_command(args) if client else None)
    else:
        source = ServiceSource(client, args.archive, playback_command(args))

    def ready(url: str) -> None:
        print(f"view of {source.label} at {url}", flush=True)
        port = url.rstrip("/").rsplit(":", 1)[-1].split("/")[0]
        print(f"(Ctrl-C to stop; from another machine through an SSH tunnel: ssh -L {port}:127.0.0.1:{port} "
              f"{socket.gethostname()}, then open {url} there)", file=sys.stderr, flush=True)

    try:
        serve(source, args.host, args.port, token=args.view_token, ssl_context=ssl_context, ready=ready)
    except OSError as err:
        raise CommandError(f"could not listen on {args.host}:{args.port}: {err.strerror or err}") from None
    return 0
