"""The `sync` pipeline: the paper's Algorithm "Generalized Actor-Critic QD-RL", one generation at a time.

    select    2 n_ga + n_pg parents from the archive service (uniform over filled cells)
    vary      GA iso+line on n_ga pairs (here), PG variation of n_pg parents (learner), the greedy actor
    journal   the offspring into the run's ledger (`services.run.ledger`, fsynced)
    evaluate  all B offspring on the evaluator pool (transitions stay in Ray's object store)
    insert    the whole batch into the archive service in one request (request id RUN:GENERATION)
    learn     the pool's transition references to the learner, then train(): G loops of G_critic / G_actor

Generation 0 evaluates B random policies. Reproducible for a seed, and across any stop: a generation after the
last checkpoint runs again from its journaled offspring (its insert may have landed, so selecting again could
give others), and a restarted learner is given the checkpoint, then trained again on the generations since
(their offspring evaluated again: the pool gives the same transitions for the same batch and key).
"""

from __future__ import annotations

import time

import numpy as np
import ray

from evaluators.evaluation import Transitions
from learner.runtime import faults
from services.run import metrics as M
from services.run.ledger import Ledger
from services.run.offspring import batch_split, compile_random_policies, insert_offspring, make_offspring
from services.run.state import RunState, interrupts_between_generations


class Phases:
    """The seconds of a generation's phases, each lap ending one."""

    def __init__(self):
        self.start = self.clock = time.perf_counter()
        self.seconds: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self.clock
        self.clock = now

    @property
    def total(self) -> float:
        return time.perf_counter() - self.start


class SyncLoop:
    """Generations over an evaluator pool, the archive service and a learner (None for MAP-Elites)."""


    def __init__(self, state: RunState, pool, learner=None):
        self.state, self.pool, self.learner = state, pool, learner
        self.policy = pool.policy
        self.ledger = Ledger(state.run.ledger)
        self.journaled = self.ledger.records_from(state.generation)  # generation -> its offspring, after the checkpoint
        state.on_checkpoint = self._checkpointed

    @staticmethod
    def describe(config) -> str:
        """What `compile` compiles."""
        t = config.task
        return f"the {t.name} rollout ({config.batch_size} policies x {t.episode_length} steps)"

    def compile(self) -> dict[str, float]:
        """Compile a generation's programs (or load them from the persistent cache) before the first one: the
        rollout on every worker and, concurrently, the learner's updates. Seconds per part."""
        c, policy = self.state.config, self.policy
        episodes = [Transitions.shapes(b, c.task.episode_length, policy.obs_size, policy.action_size)
                    for b in sorted(set(self.pool.split(c.batch_size)))]  # each worker's share
        learner = self.learner.compile.remote(batch_split(c).pg, episodes=episodes) if self.learner else None
        seconds = {"driver": compile_random_policies(self.state, self.policy),
                   "rollout": max(self.pool.warmup(c.batch_size))}
        if learner is not None:
            seconds["learner"] = ray.get(learner)
        return seconds

    def run(self) -> str:
        """Run to the budget; returns what stopped it."""
        with interrupts_between_generations() as interrupted:  # Ctrl-C and SIGTERM: at the end of a generation
            try:
                while (reason := self.state.done()) is None and not interrupted():
                    self.step()
                self.state.checkpoint()
            finally:
                self.close()
        return reason

    def close(self) -> None:
        self.ledger.close()

    def _checkpointed(self, generation: int) -> None:
        """A checkpoint of `generation` generations is written: their offspring are no longer needed."""
        self.ledger.rotate()
        self.ledger.drop_before(generation)
        self.journaled = {g: r for g, r in self.journaled.items() if g >= generation}

    def step(self) -> dict:
        """One generation; returns its metrics row."""
        state, g, phases = self.state, self.state.generation, Phases()
        record = self.journaled.get(g)
        if record is None:
            try:
                groups, parent_ids = self._offspring(g, phases)
            except ray.exceptions.RayActorError as err:  # the learner was lost while it made them
                self._learner_lost(err)
                groups, parent_ids = make_offspring(state, self.policy, self.learner, g).wait()  # the same parents
            self.journaled[g] = record = {"generation": g, "groups": groups, "parent_ids": parent_ids}
            self.ledger.append(record)
        groups, parent_ids = record["groups"], record["parent_ids"]
        phases.lap("vary")
        result = self._evaluate(record)
        phases.lap("evaluate")
        columns, archive = insert_offspring(state, g, groups, parent_ids, result.evaluation, result.keys,
                                            result.slots)
        faults.point("inserted", g)
        phases.lap("insert")
        columns[M.ENV_STEPS] = int(np.sum(result.evaluation.episode_lengths))
        if self.learner is not None:
            try:
                trained = self._learn(result.transitions)
            except ray.exceptions.RayActorError as err:
                self._learner_lost(err)
                trained = self._learn(result.transitions)  # the transitions are still in the object store
            state.add_transitions(columns[M.ENV_STEPS])
            columns.update(M.learner_columns(trained))
        phases.lap("learn")
        return state.close_generation(columns, phases.total, {**phases.seconds, "checkpoint": 0.0}, archive=archive)

    def _evaluate(self, record: dict):
        genotypes = np.concatenate(list(record["groups"].values())).astype(np.float32)
        return self.pool.evaluate(genotypes, self.state.keys(record["generation"]).evaluation)

    def _learner_lost(self, err: Exception) -> None:
        """The restarted learner, given the last checkpoint, trained again on each generation since: what it was."""
        for g in range(self.state.learner_lost(err), self.state.generation):
            self._learn(self._evaluate(self.journaled[g]).transitions)

    def _offspring(self, g: int, phases: Phases):
        offspring = make_offspring(self.state, self.policy, self.learner, g)
        phases.lap("select")
        return offspring.wait()

    def _learn(self, transitions: list[ray.ObjectRef]) -> dict:
        added = self.learner.add_episodes.remote(transitions)  # straight from the object store
        return ray.get([added, self.learner.train.remote()])[1]
