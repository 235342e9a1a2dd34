"""The columns of a run's metrics rows (`metrics.jsonl`, `metrics.csv`: one row per generation), each named
here once. The loops' rows are made by `services.run.state.RunState.close_generation`; the readers (the
progress line, compare, profile) name columns by these constants.
"""

from __future__ import annotations

from archive_store.archive import ORIGINS

# counters
GENERATION, EVALUATIONS, TIME = "generation", "evaluations", "time"  # time: wall-clock over every session
# the archive after the generation (the archive service's Metrics of the same names)
QD_SCORE, COVERAGE, MAX_FITNESS, MEAN_FITNESS, NUM_ELITES = (
    "qd_score", "coverage", "max_fitness", "mean_fitness", "num_elites")
ARCHIVE = (QD_SCORE, COVERAGE, MAX_FITNESS, MEAN_FITNESS, NUM_ELITES)
CURVES = (QD_SCORE, COVERAGE, MAX_FITNESS)  # what plots and comparisons show unless told otherwise
OPERATORS = tuple(o for o in ORIGINS if o != "init")  # the variation operators (ga, pg, actor): `init` is no variation
# seconds: each phase of the generation, and the whole generation
PHASES = ("select", "vary", "train", "evaluate", "insert", "learn", "checkpoint")
TIME_GENERATION = "time_generation"
# throughput
ENV_STEPS, ENV_STEPS_PER_S, LEARNER_STEPS_PER_S = "env_steps", "env_steps_per_s", "learner_steps_per_s"
# the learner's last train(): its module's metrics (these, and any other its update functions return, under the
# names they give them: docs/extending.md) and the replay's size
CRITIC_LOSS, ACTOR_LOSS, ALPHA, REPLAY_SIZE = "critic_loss", "actor_loss", "alpha", "replay_size"
LEARNER = (CRITIC_LOSS, ACTOR_LOSS, ALPHA, REPLAY_SIZE)
TRAIN_BOOKKEEPING = ("critic_steps", "train_seconds", "env_steps", "mean_return")  # a train() answer's, for the loop
TRAIN_RETURN = "train_return"  # single-policy: the mean return of the training episodes

def phase(name: str) -> str:
    """The column of a phase's seconds: `time_select`, ..."""
    return f"time_{name}"


def offspring(origin: str) -> str:
    """The column of the generation's offspring of an origin (init, ga, pg, actor)."""
    return f"offspring_{origin}"


def added(origin: str) -> str:
    """The column of those offspring the archive added (a new or better elite)."""
    return f"added_{origin}"


COLUMNS = (GENERATION, EVALUATIONS, TIME, *ARCHIVE, *map(offspring, ORIGINS), *map(added, ORIGINS),
           *map(phase, PHASES), TIME_GENERATION, ENV_STEPS, ENV_STEPS_PER_S, LEARNER_STEPS_PER_S, *LEARNER,
           TRAIN_RETURN)
REQUIRED = (GENERATION, EVALUATIONS, TIME)  # numbers on every row
NULLABLE = (QD_SCORE, COVERAGE, MAX_FITNESS, MEAN_FITNESS)  # numbers, or null while the archive is empty


def learner_columns(metrics: dict) -> dict:
    """The columns of a learner's (or single-policy trainer's) `train()` answer: every metric its module's
    update functions returned, a module's own included, and the learner's steps per second. A module's metric
    named as one of the run's own columns is refused (ValueError)."""
    row = {k: v for k, v in metrics.items() if k not in TRAIN_BOOKKEEPING}
    clash = sorted(set(row) & (set(COLUMNS) - set(LEARNER)))
    if clash:
        raise ValueError(f"the learner's metrics {clash} are named as columns of the run's own: name them otherwise")
    if metrics.get("train_seconds"):
        row[LEARNER_STEPS_PER_S] = metrics["critic_steps"] / metrics["train_seconds"]
    return row


def rate(count: float, seconds: float) -> float | None:
    return count / seconds if seconds > 0 else None
