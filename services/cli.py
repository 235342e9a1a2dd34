"""The `gacqd` command line: each subcommand a `Command` (its name, help, handler and a function adding its
flags), its handler a lazily imported `module:function`.

Building the parser imports nothing heavy (`gacqd --help` answers at once). An expected failure (a bad
config key, a folder that is not a run, a port in use, an archive service's refusal) is one line on stderr
and a non-zero exit, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable
from typing import NamedTuple

from evaluators.task_specs import TASKS
from services.common.arguments import CommandError, add_archive_access, add_listen_arguments, floats, ints, positive_int
from services.common.config import DEFAULT_PRESET, RunConfig

EXAMPLES = """examples:
  gacqd run --preset pga-me-td3 --task ant_uni --generations 30 --set task.episode_length=100
  gacqd resume runs/RUN_DIR --generations 60          continue a run, here with a larger budget
  gacqd compare runs/*                                statistics, tests and curves over runs
  gacqd playback runs/RUN_DIR --best --video best.gif the fittest elite's own evaluation again
  gacqd archive serve --preset pga-me-td3 --dir runs/archive --token T
  gacqd archive metrics --archive 127.0.0.1:50051 --token T"""


class Formatter(argparse.RawDescriptionHelpFormatter):
    """An option's default after its help (where it has one that its help does not already say);
    descriptions and examples as written."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.option_strings and "default" not in text and action.default not in (None, False, [],
                                                                                         argparse.SUPPRESS):
            text += " (default: %(default)s)"
        return text


class Parser(argparse.ArgumentParser):
    """A usage error in one line naming the help (argparse prints the whole usage first); exit code 2. Its
    subcommands' parsers are of this class too."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _config_arguments(p: argparse.ArgumentParser, preset_default: str | None,
                      preset_help: str = "a preset (see `gacqd run --list-presets`)") -> None:
    p.add_argument("--preset", default=preset_default, help=preset_help)
    p.add_argument("--task", default=None, choices=list(TASKS), help="task.name (default: the preset's, ant_uni)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field by its dotted name, e.g. task.episode_length=10 (repeatable)")


def _budget_arguments(p: argparse.ArgumentParser) -> None:
    budget = p.add_argument_group("budget (the first limit reached stops the run; the preset's: 1,000,000 "
                                  "evaluations)")
    budget.add_argument("--generations", type=positive_int, default=None, help="budget.generations")
    budget.add_argument("--evaluations", type=positive_int, default=None, help="budget.evaluations")
    budget.add_argument("--time-limit", default=None, help="budget.time_limit: wall-clock, e.g. 21h, 90m, 1h30m")


def _service_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray on loopback)")
    add_archive_access(p, what="a running archive service (default: one embedded in the run directory)")
    p.add_argument("--quiet", action="store_true", help="plain log lines instead of the live progress line")


# ---- each command: its name, what it does, its handler (`module:function`, imported when it runs), its flags

def run_flags(p: argparse.ArgumentParser) -> None:
    _config_arguments(p, preset_default=DEFAULT_PRESET)
    p.add_argument("--list-presets", action="store_true", help="list the presets and exit")
    _budget_arguments(p)
    p.add_argument("--seed", type=int, default=None, help="seed (default: the preset's, 0)")
    p.add_argument("--deterministic", action="store_true",
                   help="evaluate Gaussian-head (SAC, DroQ) policies by their mean action")
    p.add_argument("--show-config", action="store_true", help="print the resolved config as TOML and exit")
    p.add_argument("--run-dir", default=None, help="a new or empty folder (default: runs/PRESET_TASK_sSEED_TIME)")
    _service_arguments(p)


def resume_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR")
    _budget_arguments(p)
    _service_arguments(p)


def compare_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories (config.toml + metrics.jsonl)")
    p.add_argument("--out", default="compare", help="folder for the PNGs and compare.json")
    p.add_argument("--metrics", nargs="+", default=None, metavar="METRIC",
                   help="metrics.jsonl keys to compare, after the run directories (default: QD-score, coverage "
                        "and max fitness)")
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of tables")


def profile_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def playback_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", nargs="?", default=None, metavar="RUN_DIR",
                   help="a run directory (its archive/ store) or an archive directory; or use --archive")
    add_archive_access(p, what="an archive service instead of a run directory")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--cell", type=int, default=None, help="the elite of this cell")
    which.add_argument("--best", action="store_true", help="the fittest elite (the default)")
    which.add_argument("--near", type=floats, default=None, metavar="d1,d2,...",
                       help="the elite whose descriptor is nearest to this one")
    p.add_argument("--seed", type=int, default=None, help="play another episode, from the start state and under "
                   "the key jax.random.PRNGKey(SEED) (default: the elite's own)")
    p.add_argument("--episode-length", type=positive_int, default=None, help="T (default: the archive's)")
    sampling = p.add_mutually_exclusive_group()
    sampling.add_argument("--stochastic", dest="stochastic", action="store_true", default=None,
                          help="sample actions (Gaussian-head policies; default: as the archive evaluated them)")
    sampling.add_argument("--deterministic", dest="stochastic", action="store_false", default=None,
                          help="take the mean action")
    p.add_argument("--video", default=None, metavar="PATH.gif", help="render the episode to this GIF")
    p.add_argument("--width", type=positive_int, default=320, help="GIF width in pixels")
    p.add_argument("--height", type=positive_int, default=240, help="GIF height in pixels")
    p.add_argument("--fps", type=float, default=None, help="GIF frame rate (default: real time)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def view_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", nargs="?", default=None, metavar="RUN_DIR", help="a run directory (live or finished)")
    add_archive_access(p, what="an archive service (with a RUN_DIR: the one the run used)")
    add_listen_arguments(p, 8050, "--view-token", "a token the page asks for (open it as /?token=TOKEN)",
                         "serve the page over HTTPS", "allow a non-loopback --host with neither --view-token nor TLS")


def serve_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dir", required=True, help="archive directory (created, or recovered if it exists)")
    _config_arguments(p, preset_default=None,
                      preset_help=f"the preset of the runs it is for (default: {DEFAULT_PRESET}; an existing DIR is "
                                  "checked against it only if a preset, --task, --seed, --set or --episode-length is "
                                  "given)")
    p.add_argument("--seed", type=int, default=None,
                   help=f"the runs' seed, which draws their start state (default: the preset's, {RunConfig.seed})")
    add_listen_arguments(p, 50051, "--token", "bearer token clients must send", "serve TLS",
                         "allow a non-loopback --host with neither --token nor TLS (anyone who can reach it may write)")
    p.add_argument("--max-streams", type=int, default=None,
                   help="open Watch streams at most (default: half the 16 worker threads, so unary calls are served)")
    shape = p.add_mutually_exclusive_group()
    shape.add_argument("--grid", default=None, help="archive.grid: cells per dimension, e.g. 10x10x10x10 (or 10)")
    shape.add_argument("--cvt", type=positive_int, default=None, help="archive.cvt_cells (default: 1024)")
    p.add_argument("--cvt-seed", type=int, default=None, help="archive.cvt_seed: seed of the CVT's k-means "
                   f"(default: the preset's, {RunConfig().archive.cvt_seed})")
    p.add_argument("--episode-length", type=positive_int, default=None,
                   help=f"task.episode_length, T (default: the preset's, {RunConfig().task.episode_length})")


def _archive_access(p: argparse.ArgumentParser) -> None:
    add_archive_access(p, required=True, flags=("--archive", "--address"), what="the archive service")


def info_flags(p: argparse.ArgumentParser) -> None:
    _archive_access(p)
    p.add_argument("--full", action="store_true", help="print the CVT centroids too")


def query_flags(p: argparse.ArgumentParser) -> None:
    _archive_access(p)
    p.add_argument("--cells", type=ints, default=None, help="comma-separated cell ids")
    p.add_argument("--nearest", type=floats, default=None, help="descriptor d1,d2,... (with --k)")
    p.add_argument("--k", type=positive_int, default=1)
    p.add_argument("--top", type=positive_int, default=None, help="the k fittest elites")
    p.add_argument("--box-low", type=floats, default=None, help="with --box-high: a descriptor box")
    p.add_argument("--box-high", type=floats, default=None)
    p.add_argument("--genotypes", action="store_true")
    p.add_argument("--limit", type=positive_int, default=None)


def written_flags(p: argparse.ArgumentParser) -> None:
    _archive_access(p)
    p.add_argument("--out", required=True, help="output file (.csv for export, .png for plot)")


def tasks_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episode-length", type=positive_int, default=1000, help="episode length T to show")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def evaluate_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, choices=list(TASKS), help="the task")
    p.add_argument("--batch-size", type=positive_int, default=8, help="random policies evaluated")
    p.add_argument("--episode-length", type=positive_int, default=1000, help="T: steps of each episode")
    p.add_argument("--seed", type=int, default=0, help="of the policies and their evaluation keys")
    p.add_argument("--workers", type=positive_int, default=1, help="evaluator workers (Ray actors)")
    p.add_argument("--policy-head", choices=["deterministic", "gaussian"], default="deterministic",
                   help="the policies' output")
    p.add_argument("--stochastic", action="store_true", help="sample actions of Gaussian-head policies")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


class Command(NamedTuple):
    name: str
    help: str
    handler: str  # module:function, imported only when the command runs
    flags: Callable[[argparse.ArgumentParser], None]
    description: str | None = None  # default: the help
    epilog: str | None = None


PLAYBACK = ("Roll out one elite (the fittest by default) of a run's archive or of an archive service as it was "
            "evaluated (from the run's start, under its own key, in its own slot of a batch of the same size: the "
            "stored fitness and descriptor again, exactly), print its return and descriptor next to the stored ones, "
            "and optionally render the episode to a GIF (needs an OpenGL context: EGL/OSMesa).")
VIEW = ("Serve a page that shows, as they change: the archive (a panel per pair of descriptor dimensions, each cell "
        "coloured by its elite's fitness or origin; click one for its elite and the command that plays it back), "
        "QD-score, coverage and max fitness against evaluations and wall-clock, evaluations per second, the phases' "
        "seconds, each operator's variation utility and the run's config. Nothing is fetched from the network.")
SERVE = ("Serve a durable archive over gRPC. A new DIR gets an archive made for a run config (a preset, --task, "
         "--seed and --set, as `gacqd run` takes them: its tessellation, episode length, policy definition, action "
         "sampling and start state), so that `gacqd run` of that config can use it with --archive; an existing DIR "
         "is recovered as it is (and checked against a config given).")
COMPARE = ("Group run directories by (preset, task, episode length); report the median and quartiles of the final "
           "values, Wilcoxon rank-sum tests between the presets of each task and episode length "
           "(Bonferroni-corrected), the variation utility of each operator, and plot median/interquartile curves "
           "against evaluations and wall-clock time.")

COMMANDS = (
    Command("run", "a QD-RL run of a preset (a local Ray and archive unless given addresses)",
            "services.run.commands:run", run_flags, epilog="example:\n" + EXAMPLES.split("\n", 2)[1]),
    Command("resume", "continue a run from its last checkpoint, with its config (and a larger budget)",
            "services.run.commands:resume", resume_flags),
    Command("compare", "compare runs: final-value statistics, rank-sum tests and learning curves",
            "services.run.compare:command", compare_flags, COMPARE),
    Command("profile", "where a run's time went: seconds per phase, idle services", "services.run.profile:command",
            profile_flags),
    Command("playback", "roll out one elite of an archive again; print its return and descriptor, optionally render "
            "a GIF", "services.run.commands:playback", playback_flags, PLAYBACK),
    Command("view", "a live web page of a run and its archive (or of an archive service)",
            "services.view.commands:view", view_flags, VIEW,
            "examples:\n  gacqd view runs/RUN_DIR\n  gacqd view --archive 127.0.0.1:50051 --token T\n"
            "  ssh -L 8050:127.0.0.1:8050 head   # then, on the head: gacqd view /data/runs/RUN_DIR"),
    Command("tasks", "list the tasks with their sizes and solver settings", "services.run.commands:tasks", tasks_flags),
    Command("evaluate", "evaluate random policies through the evaluator pool", "services.run.commands:evaluate",
            evaluate_flags),
)
ARCHIVE_COMMANDS = (  # gacqd archive ...
    Command("serve", "serve a durable archive over gRPC (SIGTERM drains and snapshots)",
            "services.archive.commands:serve", serve_flags, SERVE),
    Command("info", "the archive's task, sizes, tessellation, policy definition and start",
            "services.archive.commands:read", info_flags),
    Command("metrics", "QD-score, coverage, max and mean fitness, number of elites", "services.archive.commands:read",
            _archive_access),
    Command("query", "elites by cells, nearest to a descriptor, top-k or in a box (JSON)",
            "services.archive.commands:read", query_flags),
    Command("export", "all elites as a CSV table", "services.archive.commands:read", written_flags),
    Command("plot", "a PNG heatmap of the archive", "services.archive.commands:read", written_flags),
)


def _add(sub, command: Command) -> None:
    p = sub.add_parser(command.name, help=command.help, description=command.description or command.help,
                       epilog=command.epilog, formatter_class=Formatter)
    p.set_defaults(handler=command.handler)
    command.flags(p)


def build_parser() -> argparse.ArgumentParser:
    """The `gacqd` parser: `COMMANDS`, with `gacqd archive ...` (`ARCHIVE_COMMANDS`) after `view`."""
    parser = Parser(prog="gacqd", formatter_class=Formatter, epilog=EXAMPLES,
                    description="Generalized Actor-Critic QD-RL (PGA-ME with TD3 / SAC / DroQ / CrossQ) as "
                                "distributed services on Ray, MJX and gRPC.")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        _add(sub, command)
        if command.name == "view":
            archive = sub.add_parser("archive", help="the archive service: serve it, or read one",
                                     formatter_class=Formatter).add_subparsers(dest="archive_command", required=True)
            for archive_command in ARCHIVE_COMMANDS:
                _add(archive, archive_command)
    return parser


def _expected_errors() -> tuple[tuple[type[BaseException], ...], tuple[type[BaseException], ...]]:
    """The errors a user can act on, said in one line: (refusals of what was asked, exit code 2; failures of
    a service, exit code 1). Their modules are imported only once a command ran, gRPC's only if it did."""
    from services.common.config import ConfigError
    from services.run.run_dir import RunDirectoryError

    failures: tuple[type[BaseException], ...] = ()
    if "grpc" in sys.modules:
        import grpc

        from services.archive.server import PortUnavailable

        failures = (PortUnavailable, grpc.RpcError)
    return (ConfigError, RunDirectoryError), failures


def main(argv: list[str] | None = None) -> int:
    from learner.runtime.cluster import use_compilation_cache

    args = build_parser().parse_args(argv)
    use_compilation_cache()  # before any subcommand imports JAX: the driver and its Ray workers share it
    module, _, function = args.handler.partition(":")
    name = f"gacqd {args.command}" + (f" {args.archive_command}" if args.command == "archive" else "")
    try:
        return getattr(importlib.import_module(module), function)(args)
    except KeyboardInterrupt:
        return 130
    except Exception as err:
        refusals, failures = _expected_errors()
        if not isinstance(err, (CommandError, *refusals, *failures)):
            raise
        if hasattr(err, "code") and callable(err.code):  # a remote service's answer
            message = f"{getattr(args, 'archive', '')}: {err.code().name}: {err.details()}"
        else:
            message = str(err)
        print(f"{name}: {message}", file=sys.stderr)
        return err.code if isinstance(err, CommandError) else 2 if isinstance(err, refusals) else 1


if __name__ == "__main__":
    sys.exit(main())
