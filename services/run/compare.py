"""`gacqd compare`: statistics of final values, Wilcoxon rank-sum tests and learning curves over replications.

A replication is one run directory (`config.toml` + `metrics.jsonl`, as a run writes them);
replications are grouped by (preset, task, episode length): runs of one task at different T are different
problems and are never compared with each other. Runs of one preset whose configs differ elsewhere (a G
sweep: `learner.num_loops`) are split, each group named by the preset and the keys that set it apart,
`pga-me-td3 (learner.num_loops=500)`; the seed, budget and checkpoint keys never split a group. As in Lim,
Flageat and Cully, *Understanding the Synergies between Quality-Diversity and Deep Reinforcement Learning*:
medians and interquartile ranges over seeds, and Wilcoxon rank-sum tests on the final values with the
Holm-Bonferroni correction (and the plain Bonferroni one beside it); and its variation-utility table (the
share of each operator's offspring that entered the archive, from the rows' `offspring_ORIGIN` and
`added_ORIGIN`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import os
import re
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from archive_store.serialization import jsonable
from services.common import config as cfg
from services.run import metrics as M
from services.run.run_dir import RunDirectory

DEFAULT_METRICS = M.CURVES
UTILITY_ORIGINS = M.OPERATORS  # the variation operators whose offspring the utility table counts
X_AXES = (M.EVALUATIONS, M.TIME)  # the curves' two x axes
GRID_POINTS = 200

Setting = tuple[str, int]  # (task, episode length T): the problem a run solves
Groups = dict[tuple[str, Setting], list["Run"]]  # (group name, setting) -> replications
_NOT_SETTINGS = ("preset", "description", "seed", "task.name", "task.episode_length", "budget.", "checkpoint.")


@dataclass
class Run:
    """One replication: where it is, what it ran, and its metrics (one float array per key, NaN for null)."""

    path: str
    preset: str
    task: str
    episode_length: int
    seed: int
    rows: dict[str, np.ndarray]
    settings: dict = field(default_factory=dict)  # the other config keys (dotted), which may split a group

    @property
    def setting(self) -> Setting:
        return self.task, self.episode_length

    def column(self, metric: str) -> np.ndarray:
        """The metric over the generations, or a ValueError naming the run if it has no such metric."""
        if metric not in self.rows:
            raise ValueError(f"{RunDirectory(self.path).metrics_jsonl}: no numeric metric {metric!r} "
                             f"(has {', '.join(sorted(self.rows))})")
        return self.rows[metric]

    def final(self, metric: str) -> float:
        """The metric's value at the last generation."""
        return float(self.column(metric)[-1])


def _not_a_run(path: str | os.PathLike) -> str | None:
    """Why `path` is no run's folder (compare passes it over), or None."""
    if not os.path.isdir(path):
        return "not a folder" if os.path.exists(path) else "does not exist"
    if not RunDirectory(os.fspath(path)).is_run:
        return "not a run (no config.toml)"
    return None


def load_run(run_dir: str | os.PathLike) -> Run:
    """Read a run directory; a ValueError names the file and what is wrong with it."""
    path = os.fspath(run_dir)
    if not os.path.isdir(path):
        raise ValueError(f"{path}: not a directory")
    run = RunDirectory(path)
    config = _check_config(run.config_table(), run.config_file)
    settings = {k: v for k, v in _flatten(_with_defaults(config, run.config_file)).items()
                if not k.startswith(_NOT_SETTINGS)}
    return Run(path, config["preset"], config["task"]["name"], config["task"].get("episode_length", 1000),
               config["seed"], _metrics(run), settings)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
    return out


def _with_defaults(config: dict, file: str) -> dict:
    """The config with every key this version has, at its default where the file leaves it out, and under its
    new name where it was renamed: an older run's config.toml does not differ from a newer one's by keys added
    since. A file this version cannot read (a newer one's) as it is. Retired keys pass over without a word."""
    logger = logging.getLogger("gacqd")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        return cfg.to_dict(cfg.load_toml(file))
    except (cfg.ConfigError, OSError, ValueError):
        return config
    finally:
        logger.setLevel(level)


def _check_config(config: dict, file: str) -> dict:
    """The fields of a run's config.toml that compare reads, checked; a ValueError names the file."""
    preset, task, seed = config.get("preset"), config.get("task"), config.get("seed")
    if not isinstance(preset, str):
        raise ValueError(f"{file}: 'preset' must be a string, got {preset!r}")
    if not isinstance(task, dict) or not isinstance(task.get("name"), str):
        raise ValueError(f"{file}: needs a [task] table with a string 'name'")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ValueError(f"{file}: 'seed' must be an integer, got {seed!r}")
    episode_length = task.get("episode_length", 1000)  # TaskConfig's default
    if not isinstance(episode_length, int) or isinstance(episode_length, bool) or episode_length < 1:
        raise ValueError(f"{file}: task.episode_length must be a positive integer, got {episode_length!r}")
    return config


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _metrics(run: RunDirectory) -> dict[str, np.ndarray]:
    """The run's numeric metrics, one array per key; a ValueError names the file and line of what is wrong."""
    file = run.metrics_jsonl
    records, numbers = [], []
    for number, record in run.numbered_rows():
        where = f"{file}:{number}"
        for key in M.REQUIRED + M.NULLABLE:
            if key not in record:
                raise ValueError(f"{where}: missing key {key!r}")
            value = record[key]
            if key in M.REQUIRED and not (_is_number(value) and math.isfinite(value)):
                raise ValueError(f"{where}: {key!r} must be a finite number, got {value!r}")
            if key in M.NULLABLE and not (value is None or _is_number(value)):
                raise ValueError(f"{where}: {key!r} must be a number or null, got {value!r}")
        records.append(record)
        numbers.append(number)
    if not records:
        raise ValueError(f"{file}: empty (no generations recorded)")
    keys = [k for k in dict.fromkeys(k for r in records for k in r)  # unknown non-numeric keys are dropped
            if all(r.get(k) is None or _is_number(r[k]) for r in records)]
    rows = {k: np.array([np.nan if r.get(k) is None else r[k] for r in records], dtype=float) for k in keys}
    for key, strictly in ((M.GENERATION, True), (M.EVALUATIONS, False), (M.TIME, False)):
        steps = np.diff(rows[key])
        bad = np.flatnonzero(steps <= 0 if strictly else steps < 0)
        if len(bad):
            raise ValueError(f"{file}:{numbers[bad[0] + 1]}: {key!r} goes from {rows[key][bad[0]]:g} to "
                             f"{rows[key][bad[0] + 1]:g}; it must {'increase' if strictly else 'not decrease'}")
    return rows


def group_runs(runs: Iterable[Run]) -> Groups:
    """Replications by (name, (task, T)), sorted by task, T, then name, each list by seed. The name is the
    preset's, with the keys that differ between its runs of that task and T where they do.

    Two runs of the same group and seed are refused: they are not independent replications.
    """
    by_preset: dict[tuple[str, Setting], list[Run]] = {}
    for run in runs:
        by_preset.setdefault((run.preset, run.setting), []).append(run)
    groups: Groups = {}
    for (preset, setting), members in by_preset.items():
        differing = sorted(k for k in set().union(*(r.settings for r in members))
                           if len({repr(r.settings.get(k)) for r in members}) > 1)
        for run in members:
            name = preset
            if differing:
                name += " (" + ", ".join(f"{k}={run.settings.get(k)}" for k in differing) + ")"
            groups.setdefault((name, setting), []).append(run)
    for (name, setting), members in groups.items():
        seeds = [r.seed for r in members]
        for seed in {s for s in seeds if seeds.count(s) > 1}:
            twice = [r.path for r in members if r.seed == seed]
            raise ValueError(f"{twice[0]} and {twice[1]} are both {name} on {label(setting)} with seed {seed}: "
                             "one replication given twice?")
    return {key: sorted(groups[key], key=lambda r: r.seed) for key in sorted(groups, key=lambda k: (k[1], k[0]))}


def label(setting: Setting) -> str:
    """`ant_uni (T=1000)`."""
    return f"{setting[0]} (T={setting[1]})"


def _by_setting(groups: Groups) -> dict[Setting, list[tuple[str, list[Run]]]]:
    settings: dict[Setting, list[tuple[str, list[Run]]]] = {}
    for (preset, setting), runs in groups.items():
        settings.setdefault(setting, []).append((preset, runs))
    return settings


def _finals(runs: Sequence[Run], metric: str) -> np.ndarray:
    return np.array([run.final(metric) for run in runs])


def summary(groups: Groups, metrics: Sequence[str] = DEFAULT_METRICS) -> list[dict]:
    """Per task and T, metric and preset: n, seeds, median, q1, q3 of the final values and the median final
    evaluations."""
    rows = []
    for (task, episode_length), members in _by_setting(groups).items():
        for metric in metrics:
            for preset, runs in members:
                finals = _finals(runs, metric)
                q1, q3 = np.percentile(finals, [25, 75])
                rows.append({"task": task, "episode_length": episode_length, "metric": metric, "preset": preset,
                             "n": len(runs),
                             "seeds": [run.seed for run in runs], "median": float(np.median(finals)),
                             "q1": float(q1), "q3": float(q3),
                             "evaluations_median": float(np.median(_finals(runs, M.EVALUATIONS)))})
    return rows


def pairwise_tests(groups: Groups, metrics: Sequence[str] = DEFAULT_METRICS) -> list[dict]:
    """Wilcoxon rank-sum tests of the final values for every pair of presets of a task and T, per metric.

    `statistic` > 0 means `a` tends higher than `b`. Each (task, T, metric) is a family of `comparisons` tests
    (its pairs): `p_holm` is the Holm-Bonferroni adjusted p (`holm`), `p_bonferroni` is `p` times
    `comparisons`, capped at 1.
    """
    from scipy import stats  # here: a run's plots (`plot_curves`) import this module and need no SciPy

    rows = []
    for (task, episode_length), members in _by_setting(groups).items():
        pairs = list(itertools.combinations(members, 2))
        for metric in metrics:
            family = len(rows)
            for (a, runs_a), (b, runs_b) in pairs:
                x, y = _finals(runs_a, metric), _finals(runs_b, metric)
                result = stats.ranksums(x, y)
                p = float(result.pvalue)
                rows.append({"task": task, "episode_length": episode_length, "metric": metric, "a": a, "b": b,
                             "n_a": len(x), "n_b": len(y),
                             "median_a": float(np.median(x)), "median_b": float(np.median(y)),
                             "statistic": float(result.statistic), "p": p, "comparisons": len(pairs),
                             "p_bonferroni": float(np.minimum(1.0, p * len(pairs)))})  # NaN stays NaN
            for row, adjusted in zip(rows[family:], holm([r["p"] for r in rows[family:]])):
                row["p_holm"] = adjusted
    return rows


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values of one family of m tests, in their order: the k-th smallest p times
    (m - k + 1), made non-decreasing in that order, capped at 1. NaN stays NaN (and counts in m)."""
    m = len(p_values)
    adjusted = [math.nan] * m
    running = 0.0
    ranked = sorted((p, i) for i, p in enumerate(p_values) if not math.isnan(p))
    for k, (p, i) in enumerate(ranked):
        running = max(running, min(1.0, (m - k) * p))
        adjusted[i] = running
    return adjusted


def variation_utility(groups: Groups) -> list[dict]:
    """Per task and T, preset and variation operator (GA, PG, the greedy actor): the share of its offspring that
    entered the archive (the paper's variation utility, %) and its additions per generation, medians and
    quartiles over seeds, over the generations after the first (generation 0 is the random initial batch).
    Operators a preset never used are left out."""
    rows = []
    for (task, episode_length), members in _by_setting(groups).items():
        for preset, runs in members:
            for origin in UTILITY_ORIGINS:
                offspring = np.array([np.nansum(run.rows.get(M.offspring(origin), np.zeros(1))[1:]) for run in runs])
                if not offspring.any():
                    continue
                added = np.array([np.nansum(run.rows.get(M.added(origin), np.zeros(1))[1:]) for run in runs])
                generations = np.array([max(len(run.rows[M.GENERATION]) - 1, 1) for run in runs])
                share = np.where(offspring > 0, 100 * added / np.maximum(offspring, 1), np.nan)
                per_generation = added / generations
                rows.append({"task": task, "episode_length": episode_length, "preset": preset, "origin": origin,
                             "n": len(runs), "utility_median": float(np.nanmedian(share)),
                             "utility_q1": float(np.nanpercentile(share, 25)),
                             "utility_q3": float(np.nanpercentile(share, 75)),
                             "added_per_generation_median": float(np.median(per_generation)),
                             "offspring_per_generation_median": float(np.median(offspring / generations))})
    return rows


def curve(runs: Sequence[Run], metric: str, x: str, points: int = GRID_POINTS
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(grid, median, q1, q3) of `metric` against `x` ("evaluations" or "time") over the runs.

    Each run is interpolated onto a grid from 0 to the smallest final x of the runs, so every point of the
    band is over all of them; before a run's first row it has no value, and the band there is NaN.
    """
    grid = np.linspace(0.0, min(run.final(x) for run in runs), points)
    values = np.stack([np.interp(grid, run.column(x), run.column(metric), left=np.nan) for run in runs])
    q1, median, q3 = np.percentile(values, [25, 50, 75], axis=0)
    return grid, median, q1, q3


def plot_curves(groups: Groups, out_dir: str, metrics: Sequence[str] = DEFAULT_METRICS) -> list[str]:
    """One PNG per task, T and metric, `{task}_T{T}_{metric}.png`: median and interquartile band per preset,
    against evaluations (left) and wall-clock time (right). Returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    paths = []
    for setting, members in _by_setting(groups).items():
        for metric in metrics:
            fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
            for color, (preset, runs) in zip(itertools.cycle(colors), members):
                for ax, x in zip(axes, X_AXES):
                    grid, median, q1, q3 = curve(runs, metric, x)
                    ax.plot(grid, median, color=color, label=f"{preset} (n={len(runs)})")
                    ax.fill_between(grid, q1, q3, color=color, alpha=0.25, linewidth=0)
            axes[0].set_xlabel(M.EVALUATIONS)
            axes[1].set_xlabel("wall-clock time (s)")
            axes[0].set_ylabel(metric + (" (%)" if metric == M.COVERAGE else ""))
            axes[0].legend(fontsize="small")
            for ax in axes:
                ax.set_xlim(left=0)
                ax.grid(alpha=0.3)
            fig.suptitle(f"{label(setting)}: {metric} (median and interquartile range over seeds)")
            path = os.path.join(out_dir, f"{_safe(setting[0])}_T{setting[1]}_{_safe(metric)}.png")
            fig.savefig(path, dpi=100, bbox_inches="tight")
            plt.close(fig)
            paths.append(path)
    return paths


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def _number(value: float, spec: str) -> str:
    return "-" if math.isnan(value) else format(value, spec)


def _fixed_width(headers: Sequence[str], rows: list[list[str]], text_columns: int) -> str:
    """Columns padded to their widest cell: the first `text_columns` left-aligned, the rest right-aligned."""
    widths = [max(len(cell) for cell in column) for column in zip(headers, *rows)]
    lines = []
    for cells in [list(headers), ["-" * w for w in widths], *rows]:
        lines.append("  ".join(cell.ljust(w) if i < text_columns else cell.rjust(w)
                               for i, (cell, w) in enumerate(zip(cells, widths))))
    return "\n".join(lines)


def format_table(summary_rows: list[dict], test_rows: list[dict], utility_rows: Sequence[dict] = ()) -> str:
    """The summary, the tests and the variation utility as plain fixed-width tables for a terminal."""
    text = "Final values over seeds (median, quartiles; evaluations: median final count)\n" + _fixed_width(
        ["task", "T", "metric", "preset", "n", "median", "q1", "q3", "evaluations"],
        [[r["task"], str(r["episode_length"]), r["metric"], r["preset"], str(r["n"]), _number(r["median"], ".2f"),
          _number(r["q1"], ".2f"),
          _number(r["q3"], ".2f"), _number(r["evaluations_median"], ".0f")] for r in summary_rows], 4)
    if test_rows:
        text += ("\n\nWilcoxon rank-sum tests on final values (z > 0: a higher; p_holm: Holm-Bonferroni over the pairs "
                 "of the task and metric; p_bonf = p x those pairs)\n"
                 + _fixed_width(["task", "T", "metric", "a", "b", "n_a", "n_b", "z", "p", "p_holm", "p_bonf"],
                                [[r["task"], str(r["episode_length"]), r["metric"], r["a"], r["b"], str(r["n_a"]),
                                  str(r["n_b"]),
                                  _number(r["statistic"], "+.3f"), _number(r["p"], ".3g"), _number(r["p_holm"], ".3g"),
                                  _number(r["p_bonferroni"], ".3g")] for r in test_rows], 5))
    if utility_rows:
        text += ("\n\nVariation utility: % of an operator's offspring added to the archive, and additions per "
                 "generation (medians over seeds, generations after the first)\n"
                 + _fixed_width(["task", "T", "preset", "operator", "n", "utility %", "q1", "q3", "added/gen",
                                 "offspring/gen"],
                                [[r["task"], str(r["episode_length"]), r["preset"], r["origin"], str(r["n"]),
                                  _number(r["utility_median"], ".2f"), _number(r["utility_q1"], ".2f"),
                                  _number(r["utility_q3"], ".2f"), _number(r["added_per_generation_median"], ".2f"),
                                  _number(r["offspring_per_generation_median"], ".1f")] for r in utility_rows], 4))
    return text


def compare(run_dirs: Sequence[str | os.PathLike], out_dir: str,
            metrics: Sequence[str] = DEFAULT_METRICS) -> dict:
    """Load, group, summarize, test and plot; also writes `out_dir/compare.json` (NaN as null).

    Returns {"summary": summary rows, "tests": test rows, "utility": variation-utility rows, "plots": PNG paths,
    "skipped": path -> why, for those given that are no run (a shell's `runs/*` holds an archive's folder, say)}.
    """
    if not run_dirs:
        raise ValueError("no run directories given")
    metrics = tuple(dict.fromkeys(metrics))
    skipped = {os.fspath(d): why for d in run_dirs if (why := _not_a_run(d))}
    runs = [d for d in run_dirs if os.fspath(d) not in skipped]
    if not runs:
        raise ValueError(f"none of the {len(run_dirs)} paths given is a run: "
                         + "; ".join(f"{path}: {why}" for path, why in skipped.items()))
    groups = group_runs(load_run(d) for d in runs)
    result = {"summary": summary(groups, metrics), "tests": pairwise_tests(groups, metrics),
              "utility": variation_utility(groups), "skipped": skipped}
    result["plots"] = plot_curves(groups, out_dir, metrics)
    with open(os.path.join(out_dir, "compare.json"), "w", encoding="utf-8") as f:
        json.dump(jsonable(result), f, indent=2, allow_nan=False)
    return result


def command(args: argparse.Namespace) -> int:
    """`gacqd compare` (its arguments: services.cli); returns the exit code."""
    try:
        result = compare(args.run_dirs, args.out, args.metrics or DEFAULT_METRICS)
    except ValueError as err:  # a folder or file refused, before anything is computed
        print(f"gacqd compare: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"gacqd compare: {err}", file=sys.stderr)
        return 1
    for path, why in result["skipped"].items():
        print(f"gacqd compare: passed over {path}: {why}", file=sys.stderr)
    if args.json:
        print(json.dumps(jsonable(result), indent=2, allow_nan=False))
        return 0
    print(format_table(result["summary"], result["tests"], result["utility"]))
    print(f"\nwrote {os.path.join(args.out, 'compare.json')} and {len(result['plots'])} plot(s):")
    for path in result["plots"]:
        print(f"  {path}")
    return 0
