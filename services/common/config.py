"""Run configuration: typed dataclasses, TOML presets, and `--set key=value` overrides.

A run's whole configuration is one `RunConfig`. The learner's and the single-policy trainer's own config
dataclasses are nested as they are (no field copying), so every key is a dotted field name:

    batch_size=8   task.episode_length=10   learner.critic_steps=20   learner.actor_critic.algorithm=sac

Presets (`services/common/presets/*.toml`) set the fields where an algorithm of the paper differs from the
defaults, which are the paper's hyperparameter table; the PGA-ME presets train at the paper's main-comparison
budget (G = 5,000), `pga-me-original` at the original PGA-ME's (G = 150).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import logging
import math
import re
import tomllib
import types
import typing
from typing import Any, Literal

from evaluators.task_specs import TASKS
from learner.config import LearnerConfig, SinglePolicyConfig
from services.common import random_keys

DEFAULT_PRESET = "pga-me-td3"  # what `gacqd run` and `gacqd archive serve` take without --preset
START_STREAM = 2**32 - 1  # fold_in stream of a run's start key; generations use streams 0, 1, 2, ...


class ConfigError(ValueError):
    """A configuration key or value that cannot be used; the message names the key."""


# ---- durations ----------------------------------------------------------------------------------

_DURATION = re.compile(r"(\d+(?:\.\d+)?)([hms])")


def parse_duration(text: str) -> float:
    """Seconds in "21h", "90m", "45s" or "1h30m"; "" is no limit (inf)."""
    if text == "":
        return math.inf
    parts = _DURATION.findall(text)
    if not parts or "".join(n + u for n, u in parts) != text.replace(" ", ""):
        raise ValueError(f"time_limit must look like '21h', '90m', '3600s' or '1h30m', got {text!r}")
    return sum(float(n) * {"h": 3600, "m": 60, "s": 1}[u] for n, u in parts)


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    name: str = "ant_uni"
    episode_length: int = 1000  # T
    # "fixed": every evaluation of the run starts from one state drawn from its seed (the paper's setting, as
    # QDax's deterministic brax tasks); "random": each evaluation from a fresh random start (robustness studies)
    start: Literal["fixed", "random"] = "fixed"

    def __post_init__(self) -> None:
        if self.name not in TASKS:
            raise ValueError(f"name must be one of {list(TASKS)}, got {self.name!r}")
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")


@dataclasses.dataclass(frozen=True)
class ArchiveConfig:
    cvt_cells: int = 1024  # a CVT of this many cells over the descriptor space ...
    grid: str = ""  # ... unless a grid is given, e.g. "32x32" (or "10" for 10 per dimension)
    cvt_seed: int = 0
    # device, with a remote archive (`--archive`, which other runs may write): read it back into the device mirror
    # this often (0: never)
    refresh_seconds: float = 60.0

    def __post_init__(self) -> None:
        if not self.refresh_seconds >= 0:
            raise ValueError(f"refresh_seconds must be >= 0, got {self.refresh_seconds}")


@dataclasses.dataclass(frozen=True)
class VariationConfig:
    p_pg: float = 0.5  # share of the batch varied by policy gradient; the rest by GA
    iso_sigma: float = 0.01  # GA iso+line: x + iso_sigma * N(0, I) + line_sigma * N(0, 1) * (y - x)
    line_sigma: float = 0.1
    actor_injection: bool = True  # the learner's greedy actor is one offspring of each generation

    def __post_init__(self) -> None:
        if not 0.0 <= self.p_pg <= 1.0:
            raise ValueError(f"p_pg must be in [0, 1], got {self.p_pg}")
        if self.iso_sigma < 0 or self.line_sigma < 0:
            raise ValueError("iso_sigma and line_sigma must be >= 0")


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    num_workers: int = 1  # evaluator actors; a generation's batch is split over them
    stochastic: bool = True  # Gaussian-head (SAC, DroQ) policies sample actions, as in the paper
    gpus_per_worker: float = -1.0  # -1: placed automatically (see services.run.processes.placement)
    placement: Literal["spread", "pack"] = "spread"  # evaluator workers over a cluster's nodes

    def __post_init__(self) -> None:
        if self.num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {self.num_workers}")


@dataclasses.dataclass(frozen=True)
class CheckpointConfig:
    every: int = 1  # generations between checkpoints of the networks, optimizers, RNG and counters
    every_seconds: float = 0.0  # also one when this many seconds passed since the last (0: by generations only)
    archive_snapshot_every: int = 50  # generations between archive snapshots (the journal covers the rest)

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"every must be >= 1, got {self.every}")
        if not self.every_seconds >= 0:
            raise ValueError(f"every_seconds must be >= 0, got {self.every_seconds}")


@dataclasses.dataclass(frozen=True)
class BudgetConfig:
    """When the run stops: the first limit reached (0 / "" = no limit of that kind)."""

    generations: int = 0
    evaluations: int = 1_000_000
    time_limit: str = ""  # e.g. "21h", "90m", "3600s", "1h30m"

    def __post_init__(self) -> None:
        parse_duration(self.time_limit)
        if self.generations < 0 or self.evaluations < 0:
            raise ValueError("generations and evaluations must be >= 0")

    @property
    def seconds(self) -> float:
        return parse_duration(self.time_limit)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    preset: str = "pga-me-td3"
    description: str = ""
    mode: Literal["gac", "single-policy"] = "gac"
    seed: int = 0
    batch_size: int = 128  # B: offspring per generation (single-policy: parallel environments)
    # device: each generation one program on this process's one device; sync: the paper's order over Ray's
    # evaluator and learner processes; auto: device unless the run has a Ray cluster (--address) or several GPUs
    pipeline: Literal["auto", "device", "sync"] = "auto"
    task: TaskConfig = TaskConfig()
    archive: ArchiveConfig = ArchiveConfig()
    variation: VariationConfig = VariationConfig()
    learner: LearnerConfig = LearnerConfig()
    single_policy: SinglePolicyConfig = SinglePolicyConfig()
    evaluation: EvaluationConfig = EvaluationConfig()
    checkpoint: CheckpointConfig = CheckpointConfig()
    budget: BudgetConfig = BudgetConfig()

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.mode == "gac" and self.batch_size < 2 and self.needs_learner:
            raise ValueError("batch_size must be >= 2 with a learner (one slot is the greedy actor)")
        if self.mode == "single-policy":
            self.single_policy.loops_per_env_step(self.batch_size)  # the update ratio fits B environments
            if self.pipeline == "device":
                raise ValueError("pipeline must be 'sync' or 'auto' for single-policy runs (device is for the GAC "
                                 "loop)")

    @property
    def needs_learner(self) -> bool:
        """MAP-Elites (no PG variation, no actor injection) runs without a learner."""
        return self.mode == "single-policy" or self.variation.p_pg > 0 or self.variation.actor_injection

    @property
    def policy_spec(self):
        return self.learner.actor_critic.policy_spec

    @property
    def stochastic_evaluation(self) -> bool:
        """Whether offspring are evaluated by sampling their actions (Gaussian heads with `stochastic`)."""
        return self.evaluation.stochastic and self.policy_spec.head == "gaussian"

    @property
    def start_key(self) -> tuple[int, int] | None:
        """The raw key of the run's one start state (`task.start = "fixed"`), drawn from its seed; None for a
        fresh random start per evaluation."""
        if self.task.start == "random":
            return None
        return random_keys.fold_in(random_keys.seed_key(self.seed), START_STREAM)


# ---- presets -------------------------------------------------------------------------------------

def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in importlib.resources.files("services.common.presets").iterdir()
                  if p.name.endswith(".toml"))


def load_preset(name: str) -> RunConfig:
    """The preset's config (its TOML over the defaults)."""
    names = preset_names()
    if name not in names:
        raise ConfigError(f"unknown preset {name!r}; presets: {', '.join(names)}")
    text = importlib.resources.files("services.common.presets").joinpath(f"{name}.toml").read_text()
    return from_dict(RunConfig, {**tomllib.loads(text), "preset": name})


def resolve(preset: str, overrides: list[str] = (), task: str | None = None) -> RunConfig:
    """A preset, then `--task`, then each `key=value` override in order. The preset's description names the
    overrides of its settings (not of the budget or seed), so config.toml does not claim the preset's values
    alone: `... (here with learner.num_loops=150)`."""
    config = load_preset(preset)
    if task is not None:
        config = override(config, "task.name", task)
    changed = []
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        config = override(config, key.strip(), value.strip())
        if not key.strip().startswith(("budget.", "seed", "description")):
            changed.append(f"{key.strip()}={value.strip()}")
    described = config.description == load_preset(preset).description
    if changed and described and config.description:
        config = dataclasses.replace(config, description=f"{config.description} (here with {', '.join(changed)})")
    return config


# ---- overrides and (de)serialization -------------------------------------------------------------

def parse_value(text: str) -> Any:
    """A TOML value (`10`, `0.5`, `true`, `[256, 256]`, `"x"`), else the text itself as a string."""
    try:
        return tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        return text


def override(config, key: str, text: str):
    """`config` with the field at dotted `key` set to the parsed `text`."""
    if key in RENAMED_KEYS:
        raise ConfigError(f"{key!r} is now {RENAMED_KEYS[key]!r}: set that")
    return _set(config, key.split("."), text, key)


def _set(obj, path: list[str], text: str, key: str):
    fields = {f.name for f in dataclasses.fields(obj)}
    name = path[0]
    if name not in fields:
        raise ConfigError(f"unknown key {key!r}: {type(obj).__name__} has no field {name!r} "
                          f"(fields: {', '.join(sorted(fields))})")
    current = getattr(obj, name)
    if len(path) == 1:
        if dataclasses.is_dataclass(current):
            example = dataclasses.fields(current)[0].name
            raise ConfigError(f"{key!r} is a section; set one of its fields, e.g. {key}.{example}")
        hint = typing.get_type_hints(type(obj))[name]
        parsed = parse_value(text)
        value = coerce(text if hint is str and not isinstance(parsed, str) else parsed, hint, key)  # grid=10: "10"
    elif not dataclasses.is_dataclass(current):
        raise ConfigError(f"unknown key {key!r}: {'.'.join(key.split('.')[:-len(path) + 1])} is not a section")
    else:
        value = _set(current, path[1:], text, key)
    try:
        return dataclasses.replace(obj, **{name: value})
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:
        raise ConfigError(_keyed(key, name, str(error))) from None


def _keyed(key: str, name: str, message: str) -> str:
    """A field's own check message under its dotted key: "p_pg must be ..." as "variation.p_pg must be ..."."""
    if message.startswith(name + " "):
        return key + message[len(name):]
    return f"{key}: {message}"


def coerce(value: Any, hint: Any, key: str) -> Any:
    """`value` checked against (and converted to) the field type `hint`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{key} must be one of {list(args)}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value in (None, "none") and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return coerce(value, inner, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be a list like [256, 256], got {value!r}")
        return tuple(coerce(v, args[0], key) for v in value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported field type {hint!r}")


# keys a config once had, read (in the config.toml of an older run) and passed over: key -> why
RETIRED_KEYS = {"checkpoint.replay_every": "every checkpoint holds the replay buffer now, by increments"}
# keys renamed: old -> new. An older run's config.toml is read under the new name; `--set OLD=...` is refused.
RENAMED_KEYS = {"learner.batch_size": "learner.minibatch_size"}


def from_dict(cls, data: dict, prefix: str = ""):
    """A `cls` from nested dicts (TOML), rejecting unknown keys (passing over `RETIRED_KEYS`, with a warning,
    and reading `RENAMED_KEYS` under their new names); missing fields keep their defaults."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for name, value in data.items():
        key = prefix + name
        if key in RENAMED_KEYS:
            key = RENAMED_KEYS[key]
            name = key.rpartition(".")[2]
        if key in RETIRED_KEYS:
            logging.getLogger("gacqd").warning("%s is no longer a setting (%s): passed over", key, RETIRED_KEYS[key])
            continue
        if name not in fields:
            raise ConfigError(f"unknown key {key!r}: {cls.__name__} has no field {name!r} "
                              f"(fields: {', '.join(sorted(fields))})")
        if dataclasses.is_dataclass(hints[name]):
            if not isinstance(value, dict):
                raise ConfigError(f"{key!r} is a section ([{key}]), got {value!r}")
            values[name] = from_dict(hints[name], value, key + ".")
        else:
            values[name] = coerce(value, hints[name], key)
    try:
        return cls(**values)
    except (ValueError, TypeError) as error:
        raise ConfigError(f"{prefix.rstrip('.') or cls.__name__}: {error}") from None


def to_dict(config, skip: frozenset[str] = frozenset(), prefix: str = "") -> dict:
    """Nested dicts of the config's fields (None fields left out, as TOML has no null; so are the dotted keys
    and sections in `skip` that hold their defaults)."""
    out = {}
    for f in dataclasses.fields(config):
        key, value = prefix + f.name, getattr(config, f.name)
        if key in skip and value == (f.default if f.default is not dataclasses.MISSING else f.default_factory()):
            continue
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value, skip, key + ".")
        elif value is not None:
            out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def unused_keys(config: RunConfig) -> frozenset[str]:
    """The keys and sections a run of `config` never reads (another algorithm's, mode's or pipeline's): its
    TOML leaves them out where they hold their defaults."""
    unused = {"learner.actor_critic." + name for name in config.learner.actor_critic.unused_fields}
    if config.mode == "single-policy":
        unused |= {"variation", "learner.num_loops", "learner.loops_batch", "learner.critic_steps",
                   "learner.actor_steps", "learner.pg_steps", "learner.pg_lr"}
    else:
        unused.add("single_policy")
        if not config.needs_learner:
            unused.add("learner")
    if config.pipeline == "device" and config.mode == "gac":  # one process on one device
        unused |= {"evaluation.num_workers", "evaluation.gpus_per_worker", "evaluation.placement"}
    elif config.pipeline == "sync" or config.mode == "single-policy":
        unused.add("archive.refresh_seconds")
    if config.policy_spec.head != "gaussian":
        unused.add("evaluation.stochastic")
    return frozenset(unused)


def ignored_keys(config: RunConfig, overrides: list[str]) -> list[str]:
    """The keys of the `key=value` overrides (a command line's `--set`s) that a run of `config` never reads: each
    is one of `unused_keys`, or inside one of its sections."""
    unused = unused_keys(config)
    keys = [item.partition("=")[0].strip() for item in overrides]
    return [key for key in keys if any(key == u or key.startswith(u + ".") for u in unused)]


def reader(config: RunConfig) -> str:
    """What decides which keys a run of `config` reads: its algorithm, mode and pipeline."""
    algorithm = config.learner.actor_critic.algorithm if config.needs_learner else "no learner"
    return f"{algorithm} in {config.mode} mode on the {config.pipeline} pipeline"


def to_toml(config) -> str:
    """The config as TOML: scalars first, then one table per section; a `RunConfig` without its unused keys
    (reading it back gives the same config: they keep their defaults)."""
    def scalar(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, float):
            return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf" if v < 0 else "nan")
        if isinstance(v, list):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        return str(v)

    def table(d: dict, name: str) -> list[str]:
        lines = [f"{k} = {scalar(v)}" for k, v in d.items() if not isinstance(v, dict)]
        if name and lines:
            lines.insert(0, f"[{name}]")
        for k, v in d.items():
            if isinstance(v, dict):
                sub = table(v, f"{name}.{k}" if name else k)
                lines += ([""] if lines else []) + sub
        return lines

    skip = unused_keys(config) if isinstance(config, RunConfig) else frozenset()
    return "\n".join(table(to_dict(config, skip), "")) + "\n"


def load_toml(path: str) -> RunConfig:
    """A run directory's `config.toml` back into a `RunConfig`."""
    with open(path, "rb") as f:
        return from_dict(RunConfig, tomllib.load(f))


def keys(config=RunConfig()) -> list[tuple[str, Any]]:
    """Every settable dotted key with its value in `config` (for docs and `--show-config`)."""
    out = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out += [(f"{f.name}.{k}", v) for k, v in keys(value)]
        else:
            out.append((f.name, value))
    return out

