"""`gacqd compare` on synthetic run directories with known final values."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from scipy import stats

from services.cli import build_parser, main
from services.run.compare import (
    compare,
    curve,
    format_table,
    group_runs,
    holm,
    load_run,
    pairwise_tests,
    plot_curves,
    summary,
    variation_utility,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# Final values per (preset, task): one per seed. ant_uni has 3 presets (3 pairs), hopper_uni 2 (1 pair).
FINALS = {
    ("pga-me-td3", "ant_uni"): {"qd_score": [100.0, 110.0, 130.0], "coverage": [40.0, 50.0, 60.0],
                                "max_fitness": [5.0, 6.0, 7.0]},
    ("pga-me-sac", "ant_uni"): {"qd_score": [200.0, 210.0, 230.0], "coverage": [45.0, 55.0, 65.0],
                                "max_fitness": [8.0, 9.0, 12.0]},
    ("pga-me-droq", "ant_uni"): {"qd_score": [50.0], "coverage": [20.0], "max_fitness": [3.0]},
    ("pga-me-td3", "hopper_uni"): {"qd_score": [10.0, 12.0, 14.0, 30.0], "coverage": [1.0, 2.0, 3.0, 4.0],
                                   "max_fitness": [1.0, 2.0, 3.0, 4.0]},
    ("pga-me-sac", "hopper_uni"): {"qd_score": [20.0, 22.0], "coverage": [2.0, 2.5],
                                   "max_fitness": [2.0, 2.5]},
}
GENERATIONS = 5
BATCH = 64


def write_run(root, preset, task, seed, finals, time_scale=1.0, episode_length=1000, num_loops=150):
    """A run directory whose metrics rise linearly to `finals`; max/mean fitness are null at generation 0."""
    path = os.path.join(root, f"{preset}-{task}-T{episode_length}-G{num_loops}-{seed}")
    os.makedirs(path)
    with open(os.path.join(path, "config.toml"), "w") as f:
        f.write(f'preset = "{preset}"\nseed = {seed}\n\n[task]\nname = "{task}"\nepisode_length = {episode_length}\n'
                f'\n[learner]\nnum_loops = {num_loops}\n\n[budget]\ngenerations = {seed + 5}\n')
    with open(os.path.join(path, "metrics.jsonl"), "w") as f:
        for g in range(GENERATIONS):
            frac = (g + 1) / GENERATIONS
            row = {"generation": g, "evaluations": BATCH * (g + 1) + seed, "time": time_scale * (g + 1.5),
                   "qd_score": frac * finals["qd_score"], "coverage": frac * finals["coverage"],
                   "max_fitness": None if g == 0 else frac * finals["max_fitness"],
                   "mean_fitness": None if g == 0 else frac * finals["max_fitness"] / 2,
                   "learner": "td3", "critic_loss": 0.5 * g}
            f.write(json.dumps(row) + "\n")
    return path


@pytest.fixture
def run_dirs(tmp_path):
    dirs = []
    for (preset, task), finals in FINALS.items():
        for seed in range(len(finals["qd_score"])):
            dirs.append(write_run(tmp_path / "runs", preset, task, seed,
                                  {m: v[seed] for m, v in finals.items()}, time_scale=1.0 + seed))
    return dirs


def test_load_run_reads_config_and_metrics(run_dirs):
    run = load_run(run_dirs[1])
    assert (run.preset, run.task, run.episode_length, run.seed) == ("pga-me-td3", "ant_uni", 1000, 1)
    np.testing.assert_array_equal(run.rows["generation"], np.arange(GENERATIONS))
    np.testing.assert_array_equal(run.rows["evaluations"], BATCH * np.arange(1, GENERATIONS + 1) + 1)
    assert run.final("qd_score") == 110.0
    assert np.isnan(run.rows["max_fitness"][0]) and run.rows["max_fitness"][-1] == 6.0
    assert "critic_loss" in run.rows and "learner" not in run.rows  # numeric extras kept, strings dropped
    with pytest.raises(ValueError, match="no numeric metric 'learner'"):
        run.column("learner")


def test_group_runs_by_preset_and_task(run_dirs):
    groups = group_runs(load_run(d) for d in reversed(run_dirs))
    ant, hopper = ("ant_uni", 1000), ("hopper_uni", 1000)
    assert list(groups) == [("pga-me-droq", ant), ("pga-me-sac", ant), ("pga-me-td3", ant),
                            ("pga-me-sac", hopper), ("pga-me-td3", hopper)]
    for (preset, (task, _)), runs in groups.items():
        assert [r.seed for r in runs] == list(range(len(FINALS[preset, task]["qd_score"])))
        assert all((r.preset, r.task) == (preset, task) for r in runs)


def test_runs_of_a_task_at_another_episode_length_are_another_problem(run_dirs, tmp_path):
    short = [write_run(tmp_path / "short", "pga-me-td3", "ant_uni", s, {"qd_score": 1.0, "coverage": 1.0,
                                                                      "max_fitness": 1.0}, episode_length=100)
             for s in range(3)]  # the same preset, task and seeds as three runs at T = 1000
    groups = group_runs(map(load_run, run_dirs + short))
    assert [len(groups["pga-me-td3", ("ant_uni", T)]) for T in (100, 1000)] == [3, 3]
    tests = pairwise_tests(groups, ("qd_score",))
    assert all(r["episode_length"] == 1000 for r in tests)  # T = 100 has one preset: nothing to test against
    rows = summary(groups, ("qd_score",))
    assert [(r["episode_length"], r["median"]) for r in rows if r["preset"] == "pga-me-td3"
            and r["task"] == "ant_uni"] == [(100, 1.0), (1000, 110.0)]
    paths = plot_curves(groups, str(tmp_path / "plots"), ("qd_score",))
    assert {os.path.basename(p) for p in paths} >= {"ant_uni_T100_qd_score.png", "ant_uni_T1000_qd_score.png"}


def test_group_runs_refuses_a_replication_twice(run_dirs):
    with pytest.raises(ValueError, match="seed 0: one replication given twice"):
        group_runs([load_run(run_dirs[0]), load_run(run_dirs[0])])


def test_summary_matches_numpy_on_the_known_finals(run_dirs):
    metrics = ("qd_score", "coverage", "max_fitness")
    rows = summary(group_runs(map(load_run, run_dirs)), metrics)
    assert len(rows) == len(FINALS) * len(metrics)
    for row in rows:
        finals = FINALS[(row["preset"], row["task"])][row["metric"]]
        assert row["n"] == len(finals) and row["seeds"] == list(range(len(finals)))
        assert row["median"] == pytest.approx(np.median(finals))
        assert row["q1"] == pytest.approx(np.percentile(finals, 25))
        assert row["q3"] == pytest.approx(np.percentile(finals, 75))
        assert row["evaluations_median"] == np.median([BATCH * GENERATIONS + s for s in range(len(finals))])
    hopper_td3 = next(r for r in rows if r["task"] == "hopper_uni" and r["preset"] == "pga-me-td3"
                      and r["metric"] == "qd_score")
    assert (hopper_td3["q1"], hopper_td3["median"], hopper_td3["q3"]) == pytest.approx((11.5, 13.0, 18.0))


def test_holm_bonferroni_by_hand():
    """p = (0.01, 0.04, 0.03): sorted 0.01 x 3 = 0.03, 0.03 x 2 = 0.06, 0.04 x 1 = 0.04 -> max(0.06, 0.04); a NaN
    stays NaN and counts in m; the cap is 1."""
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    adjusted = holm([0.2, float("nan"), 0.6])
    assert adjusted[0] == pytest.approx(0.6) and np.isnan(adjusted[1]) and adjusted[2] == pytest.approx(1.0)


def test_pairwise_tests_are_ranksums_with_bonferroni_per_task(run_dirs):
    metrics = ("qd_score", "coverage")
    rows = pairwise_tests(group_runs(map(load_run, run_dirs)), metrics)
    assert len(rows) == (3 + 1) * len(metrics)  # 3 pairs in ant_uni, 1 in hopper_uni
    pairs = {(r["task"], r["metric"], r["a"], r["b"]) for r in rows}
    assert ("ant_uni", "qd_score", "pga-me-droq", "pga-me-sac") in pairs
    assert not any(r["a"] == r["b"] for r in rows)
    capped = 0
    for row in rows:
        x = FINALS[(row["a"], row["task"])][row["metric"]]
        y = FINALS[(row["b"], row["task"])][row["metric"]]
        expected = stats.ranksums(x, y)
        comparisons = 3 if row["task"] == "ant_uni" else 1
        assert (row["n_a"], row["n_b"], row["comparisons"]) == (len(x), len(y), comparisons)
        assert row["statistic"] == pytest.approx(expected.statistic)
        assert row["p"] == pytest.approx(expected.pvalue)
        assert row["p_bonferroni"] == pytest.approx(min(1.0, comparisons * expected.pvalue))
        assert row["p"] <= row["p_holm"] <= row["p_bonferroni"] and (comparisons > 1 or row["p_holm"] == row["p"])
        capped += comparisons * expected.pvalue > 1
    assert capped  # the coverage finals overlap: some corrected p hits the cap
    td3_sac = next(r for r in rows if r["task"] == "ant_uni" and r["metric"] == "qd_score"
                   and {r["a"], r["b"]} == {"pga-me-td3", "pga-me-sac"})
    assert (td3_sac["a"], td3_sac["b"]) == ("pga-me-sac", "pga-me-td3")  # presets in sorted order
    assert td3_sac["p"] == pytest.approx(0.0495346, rel=1e-5)  # fully separated 3 vs 3
    assert td3_sac["statistic"] == pytest.approx(1.963961, rel=1e-5)  # > 0: a is the higher one
    assert td3_sac["median_a"] == 210.0 and td3_sac["median_b"] == 110.0


def test_runs_of_a_preset_with_other_settings_are_told_apart(run_dirs, tmp_path):
    """A G sweep of one preset: one group per G, named by it, tested against each other; the seed and
    budget (which differ between the seeds here) split nothing."""
    sweep = [write_run(tmp_path / "sweep", "pga-me-sac", "hopper_uni", s, {"qd_score": 100.0 * G + s, "coverage": 1.0,
                                                                          "max_fitness": 1.0}, num_loops=G)
             for G in (150, 5000) for s in range(3)]
    groups = group_runs(map(load_run, sweep))
    hopper = ("hopper_uni", 1000)
    assert list(groups) == [("pga-me-sac (learner.num_loops=150)", hopper), ("pga-me-sac (learner.num_loops=5000)",
                                                                             hopper)]
    assert [r.settings["learner.num_loops"] for r in groups["pga-me-sac (learner.num_loops=5000)",
                                                            hopper]] == [5000] * 3
    (test,) = pairwise_tests(groups, ("qd_score",))
    assert (test["a"], test["b"], test["median_a"], test["median_b"]) == (
        "pga-me-sac (learner.num_loops=150)", "pga-me-sac (learner.num_loops=5000)", 15001.0, 500001.0)


def test_curve_band_spans_only_what_every_run_has(run_dirs):
    runs = group_runs(map(load_run, run_dirs))[("pga-me-td3", ("ant_uni", 1000))]
    grid, median, q1, q3 = curve(runs, "qd_score", "time", points=101)
    assert grid[0] == 0.0 and grid[-1] == min(r.final("time") for r in runs) == GENERATIONS + 0.5
    assert np.isnan(median[grid < max(r.rows["time"][0] for r in runs)]).all()
    values = np.array([np.interp(grid[-1], r.rows["time"], r.rows["qd_score"]) for r in runs])
    assert median[-1] == pytest.approx(np.median(values))
    assert (q1[-1], q3[-1]) == pytest.approx(tuple(np.percentile(values, [25, 75])))
    assert median[-1] < np.median([r.final("qd_score") for r in runs])  # slower seeds cut off, not padded
    grid, median, _, _ = curve(runs, "qd_score", "evaluations")
    assert grid[-1] == BATCH * GENERATIONS
    assert not np.isnan(median[-1])


def test_plot_curves_writes_a_png_per_task_and_metric(run_dirs, tmp_path):
    out = tmp_path / "plots"
    paths = plot_curves(group_runs(map(load_run, run_dirs)), str(out), ("qd_score", "max_fitness"))
    assert sorted(os.path.basename(p) for p in paths) == [
        "ant_uni_T1000_max_fitness.png", "ant_uni_T1000_qd_score.png", "hopper_uni_T1000_max_fitness.png",
        "hopper_uni_T1000_qd_score.png"]
    for path in paths:
        with open(path, "rb") as f:
            data = f.read()
        assert data[:8] == PNG_SIGNATURE and len(data) > 1000


def test_format_table_is_fixed_width_with_the_values(run_dirs):
    groups = group_runs(map(load_run, run_dirs))
    summary_rows, test_rows = summary(groups, ("qd_score",)), pairwise_tests(groups, ("qd_score",))
    text = format_table(summary_rows, test_rows)
    blocks = text.split("\n\n")
    assert len(blocks) == 2
    for block, rows in zip(blocks, (summary_rows, test_rows)):
        lines = block.splitlines()[1:]  # the title, then header, rule, one line per row
        assert len(lines) == 2 + len(rows)
        assert len({len(line) for line in lines}) == 1
    hopper_td3 = next(line for line in blocks[0].splitlines() if "hopper_uni" in line and "pga-me-td3" in line)
    assert hopper_td3.split() == ["hopper_uni", "1000", "qd_score", "pga-me-td3", "4", "13.00", "11.50", "18.00",
                                 format(np.median(BATCH * GENERATIONS + np.arange(4)), ".0f")]
    td3_sac = next(line for line in blocks[1].splitlines() if "ant_uni" in line and "pga-me-td3" in line
                   and "pga-me-sac" in line)
    assert td3_sac.split()[-3:] == ["0.0495", "0.149", "0.149"]  # p, p_holm (the smallest of 3: x 3), p_bonf


@pytest.mark.parametrize("breakage, message", [
    ("no metrics", r"metrics\.jsonl: missing"),
    ("no config", r"config\.toml: missing"),
    ("empty metrics", r"metrics\.jsonl: empty"),
    ("bad json", r"metrics\.jsonl:3: not valid JSON"),
    ("missing key", r"metrics\.jsonl:2: missing key 'coverage'"),
    ("bad value", r"metrics\.jsonl:1: 'time' must be a finite number"),
    ("time backwards", r"metrics\.jsonl:4: 'time' goes from 3\.5 to 1; it must not decrease"),
    ("no preset", r"config\.toml: 'preset' must be a string"),
])
def test_load_run_names_the_file_and_the_problem(tmp_path, breakage, message):
    path = write_run(tmp_path, "pga-me-td3", "ant_uni", 0, {"qd_score": 1.0, "coverage": 1.0, "max_fitness": 1.0})
    metrics, config = os.path.join(path, "metrics.jsonl"), os.path.join(path, "config.toml")
    with open(metrics) as f:
        lines = f.read().splitlines()
    rows = [json.loads(line) for line in lines]
    if breakage == "no metrics":
        os.remove(metrics)
    elif breakage == "no config":
        os.remove(config)
    elif breakage == "no preset":
        with open(config, "w") as f:
            f.write('seed = 0\n[task]\nname = "ant_uni"\n')
    else:
        if breakage == "empty metrics":
            lines = ["", ""]
        elif breakage == "bad json":
            lines[2] = lines[2][:-5]
        elif breakage == "missing key":
            del rows[1]["coverage"]
            lines[1] = json.dumps(rows[1])
        elif breakage == "bad value":
            rows[0]["time"] = "soon"
            lines[0] = json.dumps(rows[0])
        elif breakage == "time backwards":
            rows[3]["time"] = 1.0
            lines[3] = json.dumps(rows[3])
        with open(metrics, "w") as f:
            f.write("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=message) as err:
        load_run(path)
    assert path in str(err.value)


def test_compare_command_end_to_end(run_dirs, tmp_path, capsys):
    out = str(tmp_path / "report")
    args = build_parser().parse_args(["compare", *run_dirs, "--out", out, "--metrics", "qd_score", "coverage"])
    assert args.metrics == ["qd_score", "coverage"] and args.run_dirs == run_dirs
    assert main(["compare", *run_dirs, "--out", out, "--metrics", "qd_score", "coverage"]) == 0
    printed = capsys.readouterr().out
    assert "Wilcoxon rank-sum" in printed and "pga-me-droq" in printed
    with open(os.path.join(out, "compare.json")) as f:
        saved = json.load(f)
    assert set(saved) == {"summary", "tests", "utility", "plots", "skipped"} and saved["skipped"] == {}
    assert len(saved["summary"]) == len(FINALS) * 2 and len(saved["tests"]) == 4 * 2
    assert sorted(saved["plots"]) == sorted(os.path.join(out, f"{t}_T1000_{m}.png") for t in ("ant_uni", "hopper_uni")
                                            for m in ("qd_score", "coverage"))
    for path in saved["plots"]:
        assert path in printed
        with open(path, "rb") as f:
            assert f.read(8) == PNG_SIGNATURE

    assert main(["compare", *run_dirs, "--out", out, "--json"]) == 0  # the default metrics
    printed = json.loads(capsys.readouterr().out)
    with open(os.path.join(out, "compare.json")) as f:
        assert printed == json.load(f)
    assert len(printed["plots"]) == 2 * 3


def test_compare_takes_the_runs_among_what_it_is_given_and_names_the_rest(run_dirs, tmp_path, capsys):
    """`gacqd compare runs/*` beside `gacqd archive serve --dir runs/archive` (the README's two lines): the archive's
    folder and a stray file are passed over, each named with why; the runs are compared (it refused them all)."""
    archive = tmp_path / "runs" / "archive"
    archive.mkdir()
    (archive / "archive.meta").write_bytes(b"")
    stray = tmp_path / "runs" / "notes.txt"
    stray.write_text("")
    out = str(tmp_path / "report")
    assert main(["compare", *run_dirs, str(archive), str(stray), "--out", out, "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["skipped"] == {str(archive): "not a run (no config.toml)",
                                                    str(stray): "not a folder"}
    assert f"passed over {archive}: not a run (no config.toml)" in captured.err
    assert main(["compare", str(archive), "--out", out]) == 2  # nothing to compare
    assert "none of the 1 paths given is a run" in capsys.readouterr().err


def test_compare_command_reports_a_bad_run_dir(run_dirs, tmp_path, capsys):
    empty = tmp_path / "not-a-run"
    empty.mkdir()
    (empty / "config.toml").write_text('preset = "x"\nseed = 0\n[task]\nname = "ant_uni"\n')
    assert main(["compare", run_dirs[0], str(empty), "--out", str(tmp_path / "report")]) == 2  # a refusal: exit 2
    assert f"{empty / 'metrics.jsonl'}: missing" in capsys.readouterr().err
    assert main(["compare", *run_dirs, "--out", str(tmp_path / "r2"), "--metrics", "bogus"]) == 2
    assert "no numeric metric 'bogus'" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "r2")  # refused before writing anything


def test_compare_writes_null_for_undefined_finals(tmp_path):
    dirs = [write_run(tmp_path, "pga-me-td3", "ant_uni", s, {"qd_score": 1.0 + s, "coverage": 1.0,
                                                            "max_fitness": 1.0}) for s in range(2)]
    with open(os.path.join(dirs[0], "metrics.jsonl")) as f:
        lines = f.read().splitlines()
    with open(os.path.join(dirs[0], "metrics.jsonl"), "w") as f:
        f.write("\n".join(lines[:1]) + "\n")  # one generation: max_fitness still null at the end
    result = compare(dirs, str(tmp_path / "out"), ("max_fitness",))
    assert np.isnan(result["summary"][0]["median"]) and result["tests"] == []
    with open(tmp_path / "out" / "compare.json") as f:
        assert json.load(f)["summary"][0]["median"] is None


def _with_origins(path: str, offspring: dict[str, int], added: dict[str, list[int]]) -> str:
    """Give every row after the first `offspring_ORIGIN` and the generation's `added_ORIGIN` (absent when 0, as
    the coordinator writes them); generation 0 is the random batch, with additions of its own."""
    file = os.path.join(path, "metrics.jsonl")
    with open(file) as f:
        rows = [json.loads(line) for line in f]
    rows[0].update(offspring_init=BATCH, added_init=BATCH // 2)
    for g, row in enumerate(rows[1:], 1):
        row.update({f"offspring_{o}": n for o, n in offspring.items()})
        row.update({f"added_{o}": a[g - 1] for o, a in added.items() if a[g - 1]})
    with open(file, "w") as f:
        f.write("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_variation_utility_is_the_share_of_each_operators_offspring_added(tmp_path, capsys):
    """Per operator: added / offspring over the generations after the first (the initial batch's additions are
    no operator's), and additions per generation; medians and quartiles over seeds; operators never used and
    generation 0 left out."""
    offspring = {"ga": 32, "pg": 31, "actor": 1}
    added = {0: {"ga": [4, 2, 0, 2], "pg": [8, 4, 4, 0], "actor": [1, 0, 0, 1]},
             1: {"ga": [8, 8, 0, 0], "pg": [2, 0, 0, 2], "actor": [0, 0, 0, 0]},
             2: {"ga": [0, 0, 0, 4], "pg": [0, 0, 1, 0], "actor": [1, 1, 1, 1]}}
    finals = {"qd_score": 1.0, "coverage": 1.0, "max_fitness": 1.0}
    dirs = [_with_origins(write_run(tmp_path, "pga-me-td3", "ant_uni", seed, finals), offspring, added[seed])
            for seed in added]
    dirs.append(write_run(tmp_path, "map-elites", "ant_uni", 0, finals))  # no operator counts: no rows
    rows = {r["origin"]: r for r in variation_utility(group_runs(load_run(d) for d in dirs))}
    assert list(rows) == ["ga", "pg", "actor"]
    assert all(r["preset"] == "pga-me-td3" and r["n"] == 3 for r in rows.values())
    for origin, row in rows.items():
        shares = [100 * sum(added[seed][origin]) / (4 * offspring[origin]) for seed in added]
        per_generation = [sum(added[seed][origin]) / 4 for seed in added]
        assert row["utility_median"] == pytest.approx(np.median(shares))
        assert (row["utility_q1"], row["utility_q3"]) == pytest.approx(tuple(np.percentile(shares, [25, 75])))
        assert row["added_per_generation_median"] == pytest.approx(np.median(per_generation))
        assert row["offspring_per_generation_median"] == offspring[origin]
    assert rows["actor"]["utility_median"] == 50.0  # seeds: 2, 0 and 4 of 4 actors added

    assert compare(dirs, str(tmp_path / "report"))["utility"] == list(rows.values())
    text = format_table([], [], list(rows.values()))
    assert "Variation utility" in text and "50.00" in text and "actor" in text


def test_an_older_runs_config_groups_with_a_newer_ones_of_the_same_settings(tmp_path):
    """An older config.toml lacks the keys added since and names the minibatch `learner.batch_size`: it is read
    with the defaults and the new names, so the two runs are one preset's replications, not two groups named by
    every key one of them left out."""
    finals = {"qd_score": 10.0, "coverage": 1.0, "max_fitness": 2.0}
    older = write_run(tmp_path / "runs", "pga-me-td3", "ant_uni", 0, finals)
    with open(os.path.join(older, "config.toml"), "a") as f:
        f.write("\n[checkpoint]\nreplay_every = 0\n")  # a retired key
    newer = write_run(tmp_path / "runs", "pga-me-td3", "ant_uni", 1, finals)
    with open(os.path.join(newer, "config.toml")) as f:
        text = f.read()
    with open(os.path.join(newer, "config.toml"), "w") as f:
        f.write(text.replace("[learner]\nnum_loops = 150\n", "[learner]\nnum_loops = 150\nminibatch_size = 256\n"
                                                             "loops_batch = 0\n"))
    with open(os.path.join(older, "config.toml")) as f:
        text = f.read()
    with open(os.path.join(older, "config.toml"), "w") as f:
        f.write(text.replace("[learner]\nnum_loops = 150\n", "[learner]\nnum_loops = 150\nbatch_size = 256\n"))
    groups = group_runs([load_run(older), load_run(newer)])
    assert [name for name, _ in groups] == ["pga-me-td3"] and len(next(iter(groups.values()))) == 2
