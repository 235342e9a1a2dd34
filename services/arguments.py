"""What the commands share: the archive-access flags and the client they make, the flags that are config
overrides, and `CommandError` (an expected failure, said in one line). Imports nothing heavy."""

from __future__ import annotations

import argparse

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


def tls_from_args(args: argparse.Namespace) -> bool | str | None:
    """The archive client's TLS from --tls / --tls-ca: None (plaintext), True (system roots) or a PEM path."""
    return args.tls_ca or (True if args.tls else None)


def client_from_args(args: argparse.Namespace):
    """An `ArchiveClient` for the archive-access flags."""
    from services.archive.client import ArchiveClient

    return ArchiveClient(args.archive, token=args.token, tls=tls_from_args(args))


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
