"""`gacqd view` in a real headless Chromium: the page of a real tiny run (followed through a resume) and of a
real archive service on loopback, checked against the archive and the run's files; and the runs' TensorBoard
scalars, read back by TensorBoard's own reader.

Set GACQD_SCREENSHOTS=DIR to keep the pages' screenshots there (they are always written under tmp_path).
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess

import numpy as np
import psutil
import pytest
from browser import Browser
from processes import gacqd, kill_tree
from sockets import assert_loopback_only
from test_run import TINY, T

from archive_store.store import read_store
from archive_store.tessellation import Grid
from services.archive.client import ArchiveClient
from services.archive.server import ArchiveServer
from services.archive.stores import create_store
from services.common import config as cfg
from services.run import tensorboard
from services.run.run_dir import RunDirectory
from services.run.session import execute

SETTINGS = [s for s in TINY if not s.startswith("budget.generations")]
FILLED = "Number(document.getElementById('filled')?.dataset.filled ?? -1)"


@pytest.fixture(scope="module")
def browser():
    page = Browser()
    yield page
    page.close()


def start_view(*args: str) -> tuple[subprocess.Popen, str]:
    """`gacqd view ARGS --port 0` as its own process, and the URL it prints."""
    proc = subprocess.Popen(gacqd("view", *args, "--port", "0"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    output = []
    while not (line := proc.stdout.readline()).startswith("view of "):
        output.append(line)
        assert line or proc.poll() is None, "gacqd view exited:\n" + "".join(output)
    return proc, line.split(" at ")[-1].strip()


def keep_screenshot(browser: Browser, tmp_path, name: str) -> str:
    path = str(tmp_path / name)
    browser.screenshot(path)
    if os.environ.get("GACQD_SCREENSHOTS"):
        os.makedirs(os.environ["GACQD_SCREENSHOTS"], exist_ok=True)
        shutil.copy(path, os.environ["GACQD_SCREENSHOTS"])
    assert os.path.getsize(path) > 10_000  # a drawn page, not a blank one
    return path


def click_cell(browser: Browser, cell: int) -> None:
    """What Plotly tells the page when a cell's point or bin is clicked."""
    browser.evaluate(f"document.getElementById('archive').emit('plotly_click', {{points: [{{customdata: {cell}}}]}})")


def page_last_row(browser: Browser) -> dict:
    return browser.evaluate("Object.fromEntries([...document.querySelectorAll('#last-row [data-key]')]"
                            ".map((td) => [td.dataset.key, td.dataset.value]))")


def assert_page_shows(browser: Browser, run: RunDirectory) -> None:
    """The page's filled cells are the archive's elites, and its last row is the metrics file's, value by value."""
    archive, _, _ = read_store(run.archive)
    last = run.rows()[-1]
    assert browser.wait_for(f"{FILLED} === {archive.num_elites} && {FILLED}") == archive.num_elites
    assert archive.num_elites == last["num_elites"]
    shown = page_last_row(browser)
    assert set(shown) == {k for k, v in last.items() if not isinstance(v, list)}
    for key, value in shown.items():
        expected = last[key]
        if expected is None or (isinstance(expected, float) and not math.isfinite(expected)):
            assert value == "", key
        elif isinstance(expected, (int, float)):
            assert float(value) == pytest.approx(expected, rel=1e-12), key
        else:
            assert value == str(expected), key


def test_the_view_of_a_run_shows_its_archive_and_rows_and_follows_a_resume(ray_session, browser, tmp_path):
    run_dir = execute(cfg.resolve("pga-me-td3", SETTINGS + ["budget.generations=2"]), str(tmp_path / "run"),
                      quiet=True)["run_dir"]
    run = RunDirectory(run_dir)
    proc, url = start_view(run_dir)
    try:
        assert url.startswith("http://127.0.0.1:")
        assert assert_loopback_only(psutil.Process(proc.pid))  # the page's server, on 127.0.0.1 alone
        browser.open(url)
        browser.wait_for("document.body?.dataset.ready === '1'")
        assert_page_shows(browser, run)

        # one more generation while the page is open: it follows the run's service and its metrics file
        execute(cfg.resolve("pga-me-td3", SETTINGS + ["budget.generations=3"]), run_dir, resume=True, quiet=True)
        browser.wait_for("document.querySelector('#last-row [data-key=generation]')?.dataset.value === '2'")
        assert_page_shows(browser, run)

        # a click on a cell shows its elite and the command that plays it back
        archive, _, _ = read_store(run.archive)
        best = int(archive.top(1)[0])
        click_cell(browser, best)
        card = browser.evaluate("({text: document.getElementById('elite').innerText, "
                                "...document.getElementById('elite').dataset})")
        assert card["cell"] == str(best) and f"gacqd playback {run.path} --cell {best}" in card["text"]
        assert float(card["fitness"]) == float(archive.fitness[best])
        assert int(card["generation"]) == int(archive.generation[best])
        origins = browser.evaluate("document.getElementById('utility-table').innerText")
        assert "pg" in origins and "ga" in origins
        keep_screenshot(browser, tmp_path, "view-run.png")
        assert browser.console == []
    finally:
        kill_tree(proc)


def test_the_view_of_an_archive_service_follows_its_inserts(browser, tmp_path):
    config = cfg.resolve("map-elites", SETTINGS, task="halfcheetah_uni")  # two descriptors, on a 2-D grid
    store = create_store(str(tmp_path / "archive"), "halfcheetah_uni", Grid([8, 8]), T, config.policy_spec.to_dict())
    server = ArchiveServer(store, token="secret")
    client = ArchiveClient(server.address, token="secret")
    rng = np.random.default_rng(0)
    size = client.info()["genotype_size"]

    def insert(n: int) -> None:
        client.insert(rng.normal(size=(n, size)).astype(np.float32), rng.normal(size=n) * 10,
                      rng.uniform(size=(n, 2)), origin=list(rng.choice(["ga", "pg"], n)))

    insert(20)
    proc, url = start_view("--archive", server.address, "--token", "secret")
    try:
        browser.open(url)
        browser.wait_for("document.body?.dataset.ready === '1'")
        assert browser.wait_for(f"{FILLED} === {store.archive.num_elites} && {FILLED}") == store.archive.num_elites
        before = store.archive.num_elites
        insert(30)  # the page hears of it from the Watch stream
        filled = store.archive.num_elites
        assert filled > before
        assert browser.wait_for(f"{FILLED} === {filled} && {FILLED}") == filled
        assert browser.evaluate("document.getElementById('status').textContent") == "live"
        best = int(store.archive.top(1)[0])
        click_cell(browser, best)
        card = browser.evaluate("document.getElementById('elite').innerText")
        assert f"gacqd playback --archive {server.address} --token TOKEN --cell {best}" in card
        keep_screenshot(browser, tmp_path, "view-archive.png")
        assert browser.console == []
    finally:
        kill_tree(proc)
        client.close()
        server.stop()


def test_the_view_refuses_other_addresses_without_a_token_or_tls(tmp_path):
    result = subprocess.run(gacqd("view", "--archive", "127.0.0.1:1", "--host", "0.0.0.0"), capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 2 and "--view-token" in result.stderr


def read_scalars(log_dir: str) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the event files under `log_dir`, as TensorBoard itself reads them (purges applied)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(log_dir, size_guidance={"scalars": 0})
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def expected_scalars(rows: list[dict]) -> dict[str, list[tuple[int, float]]]:
    out: dict[str, list[tuple[int, float]]] = {}
    for row in rows:
        for name, value in tensorboard.scalars(row).items():
            out.setdefault(tensorboard.TAG_PREFIX + name, []).append((row["evaluations"], value))
    return out


def assert_event_files_hold(run: RunDirectory) -> None:
    read, expected = read_scalars(run.tensorboard), expected_scalars(run.rows())
    assert set(read) == set(expected) and "metrics/qd_score" in read
    for tag, points in expected.items():
        assert [s for s, _ in read[tag]] == [s for s, _ in points], tag
        np.testing.assert_allclose([v for _, v in read[tag]], [v for _, v in points], rtol=1e-6, err_msg=tag)


def test_tensorboard_scalars_are_the_metrics_rows_also_after_a_resume(ray_session, tmp_path):
    run_dir = execute(cfg.resolve("map-elites", SETTINGS + ["budget.generations=2"]), str(tmp_path / "run"),
                      quiet=True)["run_dir"]
    run = RunDirectory(run_dir)
    assert_event_files_hold(run)
    shutil.copytree(run.checkpoints, tmp_path / "at-2")
    execute(cfg.resolve("map-elites", SETTINGS + ["budget.generations=3"]), run_dir, resume=True, quiet=True)
    assert_event_files_hold(run)
    # the checkpoint of generation 2 lost: the next resume drops generation 2's row and runs it again, so the
    # event files must forget what they held at its step
    shutil.rmtree(run.checkpoints)
    shutil.copytree(tmp_path / "at-2", run.checkpoints)
    execute(cfg.resolve("map-elites", SETTINGS + ["budget.generations=4"]), run_dir, resume=True, quiet=True)
    assert [r["generation"] for r in run.rows()] == [0, 1, 2, 3]
    assert_event_files_hold(run)
