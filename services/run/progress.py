"""What a run says while it runs: one line per generation with its ETA, and what a generation costs.

Until the learner's replay holds a training batch, a GAC run's generations are GA-only (PG variation and the
greedy actor would train on the empty buffer's zero rows): the first ceil(batch / (B x T)) at least, more
where episodes end early, and again after a resume whose checkpoint has no replay buffer. Those
generations skip the learner's work, so the ETA is taken from the generations after them.
"""

from __future__ import annotations

import collections
import math
import statistics
import sys
from typing import TextIO

from services.common.config import RunConfig
from services.run import metrics as M
from services.run.budget import eta_seconds, generations_planned


class Progress:
    """One line per generation: rewritten in place on a terminal, appended otherwise (or with quiet).

    The ETA is at the median pace of the last 10 generations, leaving out the first of this session (which
    pays for what was not compiled ahead) and, in a run with a learner, the GA-only ones (which skip its
    work); until such a generation ends there is none.
    """

    def __init__(self, config: RunConfig, quiet: bool = False, stream: TextIO = sys.stdout):
        self.config, self.stream = config, stream
        self.live = stream.isatty() and not quiet
        self.recent: collections.deque[float] = collections.deque(maxlen=10)
        self.seen = 0
        planned = generations_planned(config)
        self.of = f"/{planned:,}" if planned else ""

    def __call__(self, row: dict) -> None:
        self.seen += 1
        if self.seen > 1 and not self._ga_only(row):
            self.recent.append(row[M.TIME_GENERATION])
        eta = eta_seconds(self.config, row, statistics.median(self.recent)) if self.recent else None
        best, rate = row[M.MAX_FITNESS], row.get(M.ENV_STEPS_PER_S)
        generation = row[M.GENERATION]  # metrics' numbering, from 0; then how many are done of the budget's
        done = f"({generation + 1:,}{self.of})"
        text = (f"gen {generation:>6,} {done:>13}  evals {row[M.EVALUATIONS]:>9,}  QD {row[M.QD_SCORE]:>12,.1f}  "
                f"cov {row[M.COVERAGE]:5.1f}%  max {'-' if best is None else f'{best:9.2f}'}  "
                f"{row[M.TIME_GENERATION]:6.2f} s/gen  {rate or 0:>9,.0f} env steps/s  ETA {format_seconds(eta)}")
        if self.live:
            self.stream.write("\r\033[K" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def _ga_only(self, row: dict) -> bool:
        """A generation of a run with a learner that made no PG or actor offspring (its replay was short)."""
        return self.config.needs_learner and not (row.get(M.offspring("pg")) or row.get(M.offspring("actor")))

    def close(self) -> None:
        if self.live:
            self.stream.write("\n")
            self.stream.flush()


def format_seconds(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s" if m else f"{s}s"


def generations_without_pg(config: RunConfig) -> int:
    """The generations at least that make no PG offspring: the first (random genotypes), then GA-only ones
    until the evaluations' transitions (B x T each, fewer where episodes end early) fill a training batch."""
    return max(1, math.ceil(config.learner.minibatch_size / (config.batch_size * config.task.episode_length)))


def generation_cost(config: RunConfig, first: int = 0) -> str:
    """What one generation computes, in words: evaluations and env steps, the learner's steps, and which
    generations from the `first` this session runs (0-based: a resume's checkpoint) are random or GA-only."""
    c, t, B = config.learner.for_batch(config.batch_size), config.task, config.batch_size
    words = f"{B} evaluations of up to {t.episode_length:,} steps"
    if config.mode == "single-policy":
        updates = B * t.episode_length * config.single_policy.critic_updates_per_transition
        return (f"{B} environments x {t.episode_length:,} steps of training with {updates:,.0f} critic updates, then "
                "the greedy actor's evaluation")
    if config.needs_learner:
        from services.run.offspring import batch_split

        pg, k = batch_split(config).pg, generations_without_pg(config)
        low, last = max(first, 1), k - 1  # numbered from 0, as metrics.csv and the progress line number them
        ga_only = (f"generations {low}-{last:,} are GA-only" if last > low else
                   f"generation {last} is GA-only" if last == low else "")
        words += (f"; the learner's train() of G = {c.num_loops:,} loops: {c.num_loops * c.critic_steps:,} critic and "
                  f"{c.num_loops * c.actor_steps:,} actor steps of {c.minibatch_size} transitions, and PG variation: "
                  f"{pg} offspring x {c.pg_steps} steps")
        random = "Generation 0 is random" if first == 0 else ""
        if random or ga_only:
            words += ". " + (f"{random} and {ga_only}" if random and ga_only else (random or ga_only[0].upper() +
                                                                                   ga_only[1:]))
        if ga_only:
            words += (f" (more where episodes end early): PG variation waits for the replay to hold a training batch "
                      f"({c.minibatch_size} transitions)")
    return words
