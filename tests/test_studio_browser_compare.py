"""The Review tab's run comparison shows where each run started, in a real browser (issue 25, item 5).

Debian's chromium driven by playwright, as in ``test_studio_browser_goals.py``. The workspace
is made before the studio opens: a ball goal captured with the simulator's truth, two centroid
runs toward it from different seeds (different starts), and a copy of one as a run recorded
before the start was (its start fields removed). The comparison's table must show each run's
start distance in mm (the recorded one), which runs started from which seed, and a blank start for the old run; then
"Run them from this start" runs the centroid baseline again from run 1's seed, and the new run
starts where run 1 did. Screenshots: ``/tmp/compare_starts.png``, ``/tmp/compare_same_start.png``.
"""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

import pytest

from tactile_studio.studio.app import Studio, StudioConfig
from tests.browser import playwright_api, studio_in_browser  # skips this module without a browser
from tests.support import ball_goal_and_runs, free_port, wait_until

expect = playwright_api.expect
WAIT_MS = 90_000  # a busy shared machine


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A goal and three runs toward it: two from seeds 11 and 12, one as recorded before issue 25."""
    root = tmp_path_factory.mktemp("workspace")
    ball_goal_and_runs(root, {"centroid-a": 11, "centroid-b": 12})
    old = root / "runs" / "old"
    shutil.copytree(root / "runs" / "centroid-a", old)
    meta = json.loads((old / "run.json").read_text())
    del meta["metrics"]["start"], meta["metrics"]["edge_held"], meta["info"]["seed"]
    (old / "run.json").write_text(json.dumps(meta))
    return root


@pytest.fixture(scope="module")
def studio(workspace):
    s = Studio(StudioConfig(rig="sim:ball", port=free_port(), workspace=workspace)).start()
    yield s
    s.close()


@pytest.fixture(scope="module")
def page(studio, tmp_path_factory):
    with studio_in_browser(studio.url, tmp_path_factory.mktemp("chromium-profile"), WAIT_MS) as pg:
        yield pg


def _start_l2(workspace: Path, name: str) -> float:
    return json.loads((workspace / "runs" / name / "run.json").read_text())["metrics"]["start"]["l2_mm"]


def test_the_comparison_shows_each_runs_start_distance(workspace, page):
    page.get_by_role("tab", name="Review").click()
    page.get_by_role("button", name="Refresh").click()
    table = page.locator("table", has_text="L2 [mm] start → final").first
    expect(table).to_be_visible()
    expect(table.locator("tbody tr")).to_have_count(3)
    headers = [h.strip() for h in table.locator("thead th").all_inner_texts()]
    l2_col = headers.index("L2 [mm] start → final")
    assert "edge held" in headers
    cells = {}
    for row in table.locator("tbody tr").all():
        texts = [t.strip() for t in row.locator("td").all_inner_texts()]
        cells[texts[1]] = texts
    a, b = _start_l2(workspace, "centroid-a"), _start_l2(workspace, "centroid-b")
    assert cells["centroid-a"][l2_col].startswith(f"{a:.3f} → ")
    assert cells["centroid-b"][l2_col].startswith(f"{b:.3f} → ")
    old_final = cells["centroid-a"][l2_col].split(" → ")[1]  # a copy of run a: the same end, no start recorded
    assert cells["old"][l2_col] == f"- → {old_final}"  # blank, no crash
    number = {name: texts[0] for name, texts in cells.items()}
    expect(page.get_by_text(f"starts: run {number['centroid-a']} from seed 11; run {number['centroid-b']} "
                            "from seed 12").first).to_be_visible()
    # the whole table fits the panel: every column's right edge inside the panel's
    right = table.evaluate("t => t.getBoundingClientRect().right")
    panel = table.evaluate("t => t.closest('.mantine-ScrollArea-viewport, [data-dock-tab-panel], body')"
                           ".getBoundingClientRect().right")
    assert right <= panel + 1, (right, panel)
    expect(page.get_by_text("start not recorded").first).to_be_visible()
    table.scroll_into_view_if_needed()
    time.sleep(0.3)
    page.screenshot(path="/tmp/compare_starts.png")


def _rows(table) -> dict[str, list[str]]:
    return {(texts := [t.strip() for t in row.locator("td").all_inner_texts()])[1]: texts
            for row in table.locator("tbody tr").all()}


def test_run_them_from_this_start_starts_where_the_chosen_run_did(workspace, studio, page):
    start = page.get_by_label("Start", exact=True)
    expect(start).to_have_value(re.compile(r"^run 1's start \(centroid, seed 11, \d+\.\d\d mm away\)$"))
    page.get_by_label("MPC (bundled model)").uncheck()
    box = page.get_by_label("Run steps", exact=True)
    box.fill("1")
    box.press("Enter")
    page.get_by_role("button", name="Run them from this start").click()
    status = wait_until(lambda: (st := studio.runner.status).kind == "same-start" and not st.running and st,
                        timeout_s=180, what="the same-start job to end")
    assert status.state == "done", status.error
    assert len(status.result["runs"]) == 1 and status.result["seed"] == 11
    table = page.locator("table", has_text="L2 [mm] start → final").first
    expect(table.locator("tbody tr")).to_have_count(4)
    headers = [h.strip() for h in table.locator("thead th").all_inner_texts()]
    l2_col = headers.index("L2 [mm] start → final")
    rows = _rows(table)
    new = next(name for name in rows if name.endswith("-seed11"))
    assert rows[new][2] == "centroid"
    expect(page.get_by_text(re.compile(rf"starts: runs {rows['centroid-a'][0]}, {rows[new][0]} from seed 11"))
           .first).to_be_visible()
    assert rows[new][l2_col].startswith(f"{_start_l2(workspace, 'centroid-a'):.3f} → ")  # run 1's start
    table.scroll_into_view_if_needed()
    time.sleep(0.3)
    page.screenshot(path="/tmp/compare_same_start.png")
