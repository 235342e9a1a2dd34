"""The Python API (`services.api`): a config from a preset with overrides, a run to a budget, its archive and
metrics back as numpy arrays and DataFrames, a resume to a larger budget; one tiny run of the default pipeline."""

from __future__ import annotations

import numpy as np
import pandas
import pytest

from archive_store.archive import ORIGINS
from archive_store.store import read_store
from services import api
from services.common import config as cfg
from services.common.config import ConfigError
from services.run.run_dir import RunDirectoryError

TINY = {"task.episode_length": 10, "batch_size": 8, "archive.cvt_cells": 32, "learner.num_loops": 3,
        "learner.pg_steps": 3, "learner.minibatch_size": 32, "learner.actor_critic.critic_hidden": [32, 32]}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A run of 2 generations, then resumed to 3."""
    run_dir = str(tmp_path_factory.mktemp("api") / "run")
    first = api.run(api.config("pga-me-td3", overrides=TINY), run_dir, generations=2)
    metrics_after_two = first.metrics()
    resumed = api.resume(run_dir, generations=3)
    return first, metrics_after_two, resumed


def test_a_config_from_python_values_is_the_one_set_takes():
    """`True`, lists and numbers become the --set text (`true`, a TOML array): the same config as the CLI's."""
    given = api.config("pga-me-sac", task="halfcheetah_uni",
                       overrides={"evaluation.stochastic": False, "learner.actor_critic.critic_hidden": [32, 32],
                                  "variation.p_pg": 0.25})
    assert given == cfg.resolve("pga-me-sac", ["evaluation.stochastic=false",
                                               "learner.actor_critic.critic_hidden=[32, 32]", "variation.p_pg=0.25"],
                                task="halfcheetah_uni")
    assert (given.evaluation.stochastic, given.learner.actor_critic.critic_hidden) == (False, (32, 32))
    assert api.config(overrides=["batch_size=16"]).batch_size == 16
    with pytest.raises(ConfigError, match="'learner.batch_size' is now 'learner.minibatch_size'"):
        api.config(overrides={"learner.batch_size": 64})


def test_a_run_gives_its_budget_and_its_archive_as_arrays(finished):
    first, _, _ = finished
    assert first.summary["generations"] == 2 and first.summary["stopped_by"].startswith("the generation budget")
    elites = first.archive()
    stored, _, _ = read_store(first.folder.archive)  # the archive as the run left it, read independently
    assert sorted(elites["cells"]) == sorted(stored.filled_cells)
    n = len(elites["cells"])
    assert elites["descriptors"].shape == (n, 4) and elites["fitness"].shape == (n,)
    np.testing.assert_array_equal(elites["fitness"], stored.fitness[elites["cells"]])
    assert set(elites["origin"]) <= set(ORIGINS) and elites["origin"].dtype.kind == "U"  # names, not codes
    assert "genotypes" not in elites
    with_genotypes = first.archive(genotypes=True)
    np.testing.assert_array_equal(with_genotypes["genotypes"], stored.genotypes[elites["cells"]])


def test_the_archive_and_the_metrics_as_dataframes(finished):
    first, metrics_after_two, resumed = finished
    table = resumed.archive(return_type="pandas", genotypes=True)
    elites = resumed.archive()
    assert isinstance(table, pandas.DataFrame) and len(table) == len(elites["cells"])
    assert list(table["cell"]) == list(elites["cells"]) and list(table["origin"]) == list(elites["origin"])
    np.testing.assert_array_equal(table[["d0", "d1", "d2", "d3"]].to_numpy(), elites["descriptors"])
    genotype_size = resumed.archive(genotypes=True)["genotypes"].shape[1]
    assert f"g{genotype_size - 1}" in table.columns and f"g{genotype_size}" not in table.columns
    curves = resumed.metrics(return_type="pandas")
    assert list(curves["generation"]) == [0, 1, 2] and list(metrics_after_two["generation"]) == [0, 1]
    assert curves["qd_score"].iloc[-1] == pytest.approx(resumed.summary["qd_score"])
    np.testing.assert_array_equal(resumed.metrics()["evaluations"], [8, 16, 24])


def test_a_resume_continues_to_the_larger_budget_and_keeps_it(finished):
    _, _, resumed = finished
    assert resumed.summary["generations"] == 3 and resumed.summary["evaluations"] == 24
    assert resumed.config.budget.generations == 3 and resumed.config.budget.evaluations == 0
    assert api.open_run(resumed.path).metrics()["generation"].tolist() == [0, 1, 2]


def test_refusals_name_what_is_wrong(finished, tmp_path):
    first, _, _ = finished
    with pytest.raises(ValueError, match=r"return_type must be one of \['dict', 'pandas'\], got 'numpy'"):
        first.archive(return_type="numpy")
    with pytest.raises(RunDirectoryError, match="is not a run directory"):
        api.open_run(str(tmp_path))
    with pytest.raises(RunDirectoryError):
        api.run(api.config(overrides=TINY), first.path, generations=1)  # a folder that holds a run
