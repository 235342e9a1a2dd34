"""What the commands share: the archive-access flags and the client they make, the flags that are config
overrides, and `CommandError` (an expected failure, said in one line). Imports nothing heavy."""

from __future__ import annotations

import argparse
import sys

# Command-line flags that set a config key (`--generations 50` is `--set budget.generations=50`).
OVERRIDES = {
    "generations": "budget.generations", "evaluations": "budget.evaluations", "time_limit": "budget.time_limit",
    "seed": "seed", "grid": "archive.grid", "cvt": "archive.cvt_cells", "cvt_seed": "archive.cvt_seed",
    "episode_length": "task.episode_length",
}
STRING_KEYS = ("budget.time_limit", "archive.grid")


class CommandError(Exception):
    """A failure the user can act on: `gacqd: MESSAGE` on stderr and the exit code, no traceback."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def config_overrides(args: argparse.Namespace, only: tuple[str, ...] | None = None) -> list[str]:
    """The `--set` items of the command (in order), then those of its override flags that were given
    (`OVERRIDES`; `only`: of these flags alone). `--generations` without `--evaluations` runs exactly that
    many generations (the evaluation budget is lifted)."""
    items = [] if only else list(getattr(args, "set", []))
    for flag, key in OVERRIDES.items():
        value = getattr(args, flag, None)
        if value is not None and (only is None or flag in only):
            items.append(f'{key}="{value}"' if key in STRING_KEYS else f"{key}={value}")
    if getattr(args, "generations", None) is not None and getattr(args, "evaluations", None) is None:
        items.append("budget.evaluations=0")
    if getattr(args, "deterministic", False):
        items.append("evaluation.stochastic=false")
    return items


def add_archive_access(p: argparse.ArgumentParser, required: bool = False, flags: tuple[str, ...] = ("--archive",),
                       what: str = "a running archive service") -> None:
    """--archive HOST:PORT, --token, --tls and --tls-ca: how to reach an archive service."""
    p.add_argument(*flags, dest="archive", required=required, default=None, metavar="HOST:PORT", help=what)
    p.add_argument("--token", default=None, help="bearer token of the archive service")
    p.add_argument("--tls", action="store_true", help="reach the archive service over TLS with the system's roots")
    p.add_argument("--tls-ca", default=None, metavar="PEM", help="reach it over TLS trusting this certificate")


def log_to_stderr(fmt: str = "gacqd: %(message)s") -> None:
    """The project's own log messages ("gacqd.*": placement, resume points, checkpoints, the archive's
    recoveries) on stderr at INFO; other libraries' logging is left as it is."""
    import logging

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(fmt))
    logger = logging.getLogger("gacqd")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False


def add_listen_arguments(p: argparse.ArgumentParser, port: int, token: str, token_help: str, tls_help: str,
                         insecure_help: str) -> None:
    """Where a server listens, and what guards it beyond loopback (a token, TLS, or --insecure)."""
    p.add_argument("--host", default="127.0.0.1", help=f"address to listen on (beyond loopback: {token} or TLS)")
    p.add_argument("--port", type=int, default=port, help="port (0: any free one)")
    p.add_argument(token, default=None, help=token_help)
    p.add_argument("--tls-cert", default=None, help=f"PEM certificate (with --tls-key: {tls_help})")
    p.add_argument("--tls-key", default=None, help="PEM private key of --tls-cert")
    p.add_argument("--insecure", action="store_true", help=insecure_help)


def check_listen(args: argparse.Namespace, token_flag: str, exposed: str) -> None:
    """CommandError (exit code 2) where the flags of `add_listen_arguments` cannot be served: an empty token,
    a certificate without its key, or a host beyond loopback with neither token, TLS nor --insecure (where
    anyone who can reach it could do what `exposed` says)."""
    token = getattr(args, token_flag.removeprefix("--").replace("-", "_"))
    if token == "":
        raise CommandError(f"{token_flag} must not be empty (leave it out to serve on loopback without one)", code=2)
    problem = exposure_problem(args.host, bool(token), bool(args.tls_cert or args.tls_key), args.insecure,
                               token_flag, exposed)
    if problem:
        raise CommandError(problem, code=2)
    if bool(args.tls_cert) != bool(args.tls_key):
        raise CommandError("--tls-cert and --tls-key go together", code=2)


def exposure_problem(host: str, token: bool, tls: bool, insecure: bool, token_flag: str = "--token",
                     exposed: str = "read and write the archive") -> str | None:
    """Why serving on `host` would be unsafe, or None: beyond loopback a token or TLS is needed, or `insecure`."""
    import ipaddress

    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve beyond loopback
        loopback = False
    if loopback or token or tls or insecure:
        return None
    return (f"--host {host} is reachable beyond this machine, and with neither {token_flag} nor --tls-cert/--tls-key "
            f"anyone who can reach it may {exposed}: give a token or TLS, or --insecure")


def tls_from_args(args: argparse.Namespace) -> bool | str | None:
    """The archive client's TLS from --tls / --tls-ca: None (plaintext), True (system roots) or a PEM path."""
    return args.tls_ca or (True if args.tls else None)


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated numbers, got {text!r}") from None


def ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated integers, got {text!r}") from None
