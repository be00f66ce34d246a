"""Goals, the goal view, runs in task units and the Review comparison, in a real browser (issue 12).

Debian's chromium driven by playwright, as in ``test_studio_browser.py``: one studio
(sim:ball, a temporary workspace) and one page serve the module, and the tests build on
each other in file order: capture a goal in contact (the goal view follows it), run the
centroid baseline and MPC toward it (both report mm), review and compare the two runs,
upload an image (previewed, a goal only when accepted), then open the same workspace on
sim:stick, where the ball goals are not offered. Screenshots go to ``/tmp/goals_*.png``.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tactile_studio.studio.app import Studio, StudioConfig  # noqa: E402
from tactile_studio.studio.live import GOAL_VIEW_LABEL  # noqa: E402
from tests.browser import (  # skips this module without a browser
    chromium_context,
    live_picture,
    playwright_api,
    studio_page,
    upload_goal,
    wait_for_a_new_picture,
)
from tests.support import free_port, wait_until  # noqa: E402

expect = playwright_api.expect
SHOTS = Path("/tmp")
WAIT_MS = 90_000  # a busy shared machine: a click can wait tens of seconds for the page


def start_studio(rig: str, workspace: Path) -> Studio:
    studio = Studio(StudioConfig(rig=rig, port=free_port(), workspace=workspace)).start()
    assert studio.panels["live"].goals_state is studio.state  # the app wires the goal view
    return studio


@pytest.fixture(scope="module", autouse=True)
def patient_assertions():
    """playwright's assertions wait 5 s by default, whatever the page's timeout: as long as a click here."""
    expect.set_options(timeout=WAIT_MS)
    yield
    expect.set_options(timeout=None)  # back to playwright's default for the other modules


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    return tmp_path_factory.mktemp("workspace")


@pytest.fixture(scope="module")
def studio(workspace):
    s = start_studio("sim:ball", workspace)
    yield s
    s.close()


@pytest.fixture(scope="module")
def context(tmp_path_factory):
    with chromium_context(tmp_path_factory.mktemp("chromium-profile")) as ctx:
        yield ctx


@pytest.fixture(scope="module")
def page(studio, context):
    return studio_page(context, studio.url, WAIT_MS)


def shot(page, name: str) -> Path:
    """A screenshot without the toasts (they cover the 3D view)."""
    path = SHOTS / name
    style = page.add_style_tag(content=".mantine-Notification-root, .mantine-Notifications-root {visibility: hidden}")
    page.screenshot(path=str(path))
    style.evaluate("e => e.remove()")
    return path


def text_of(page, start: str) -> str:
    return page.locator("p", has_text=start).first.inner_text()


def readout_z(page) -> float:
    m = re.search(r"z (-?\d+\.\d+)", text_of(page, "Position:"))
    assert m, "no z in the readout"
    return float(m.group(1))


def jog(page, studio, button: str) -> None:
    page.get_by_role("tab", name="Jog").click()
    page.get_by_role("button", name=button, exact=True).click()
    time.sleep(0.2)  # the click reaches the server, which posts the move
    wait_until(studio.state.motion_idle, what="the move to finish")


def _set_number(page, label: str, value) -> None:
    box = page.get_by_label(label, exact=True)
    box.fill(str(value))
    box.press("Enter")


def _job_done(page, studio, kind: str, timeout_s: float = 180.0) -> str:
    """Wait for the job of ``kind`` just started to finish; its last progress line."""
    status = wait_until(lambda: (st := studio.runner.status).kind == kind and not st.running and st,
                        timeout_s=timeout_s, what=f"the {kind} job to end")
    assert status.state == "done", status.error
    expect(page.locator("p", has_text="Job:").first).to_contain_text(re.compile(re.escape(status.name[:12]) + ".*done"))
    return status.progress.get("text", "")


def test_the_goal_view_follows_the_captured_goal(studio, page):
    view = page.locator("p", has_text="No active goal")
    expect(view.first).to_be_visible()
    wait_until(lambda: readout_z(page) > 8.0, what="the start position")
    for _ in range(2):  # the ball's top is at z = 7 mm: two 1 mm steps down press into it
        jog(page, studio, "-Z")
    page.get_by_role("tab", name="Goals").click()
    page.get_by_role("button", name="Capture goal").click()
    expect(page.locator("p", has_text="Goals:").first).to_contain_text("active: goal-001")
    meta = json.loads((studio.state.goals_dir / "goal-001.json").read_text())
    assert meta["task"] == "ball" and len(meta["truth"]["centroid_mm"]) == 2  # the simulator's truth, saved
    # the floating goal view shows goal | live | difference and the distance, at the goal: ~0 mm
    distance = page.locator("p", has_text="Distance to goal-001")
    expect(distance.first).to_contain_text("pressure centre")
    goal_image = live_picture(page, GOAL_VIEW_LABEL)
    expect(goal_image).to_be_visible()
    wait_for_a_new_picture(goal_image, WAIT_MS)
    assert goal_image.evaluate("canvas => canvas.width") >= 900  # three native frames side by side
    assert goal_image.evaluate("canvas => canvas.getBoundingClientRect().width") >= 600  # large on the page
    goal_image.click()  # enlarged over the page, live; Esc closes it
    enlarged = live_picture(page, f"{GOAL_VIEW_LABEL} (enlarged)")
    expect(enlarged).to_be_visible()
    assert enlarged.bounding_box()["width"] > goal_image.bounding_box()["width"] * 1.5
    page.keyboard.press("Escape")
    expect(enlarged).to_have_count(0)
    # the Goals tab shows the active goal at the sensor's size, with its truth
    expect(page.locator("p", has_text="ground truth: contact centre").first).to_be_visible()
    active = page.locator('xpath=//*[normalize-space(text())="Active goal"]/following::img[1]')
    assert active.evaluate("img => img.getBoundingClientRect().width") >= 300
    # move away: the ball rolls, the pressure centres part
    jog(page, studio, "+X")
    jog(page, studio, "+X")
    wait_until(lambda: (studio.panels["live"].goal_view.last or 0) and
               (studio.panels["live"].goal_view.last.centroid_mm or 0) > 0.4, what="the centroids to part")
    expect(distance.first).to_contain_text(re.compile(r"pressure centre \d+\.\d\d mm apart"))
    page.get_by_role("tab", name="Goals").click()
    time.sleep(0.5)
    shot(page, "goals_view.png")


def test_runs_toward_a_captured_goal_report_mm(studio, page):
    from tactile_studio.control.records import list_runs

    page.get_by_role("tab", name="Jobs").click()
    _set_number(page, "Control steps", 3)
    page.get_by_role("button", name="Centroid baseline").click()
    text = _job_done(page, studio, "centroid")
    assert re.search(r"L2 \d+\.\d\d mm", text), text
    expect(page.locator("p", has_text="Job:").first).to_contain_text("toward goal-001")
    _set_number(page, "CEM samples", 20)
    _set_number(page, "CEM iterations", 1)
    _set_number(page, "Refine steps", 2)
    page.get_by_role("button", name="Run MPC").click()
    text = _job_done(page, studio, "mpc")
    assert re.search(r"L2 \d+\.\d\d mm", text), text
    runs = list_runs(studio.state.runs_dir)
    assert len(runs) == 2
    for run in runs:
        meta = json.loads((run / "run.json").read_text())
        assert isinstance(meta["metrics"]["l2_mm"], float), meta["metrics"]
        assert meta["goal_truth"]["centroid_mm"] is not None and meta["info"]["goal"]["name"] == "goal-001"
    # the film strip: rows of three, labels readable in the panel, and it enlarges in a modal
    strip = page.locator('xpath=//*[normalize-space(text())="Film strip (live)"]/following::img[1]')
    strip.scroll_into_view_if_needed()
    time.sleep(0.5)  # the last strip's layout settles
    shot(page, "goals_strip.png")
    shown = strip.evaluate("img => img.getBoundingClientRect().width")
    natural = strip.evaluate("img => img.naturalWidth")
    panel = strip.evaluate("img => img.closest('[data-dock-tab-panel], .mantine-ScrollArea-viewport, body')"
                           ".getBoundingClientRect().width")
    # each 256 px tile is ~a third of the panel on the page (~100 px or more at the default width)
    assert natural >= 700 and shown / natural * 256 >= 90, (shown, natural, panel)
    strip.hover()
    page.get_by_role("button").filter(has=page.locator("svg.tabler-icon-maximize")).first.click()
    modal = page.locator(".mantine-Modal-body img").first
    expect(modal).to_be_visible()
    assert modal.evaluate("img => img.getBoundingClientRect().width") >= 700
    shot(page, "goals_strip_enlarged.png")
    page.keyboard.press("Escape")
    expect(modal).to_be_hidden()


def test_review_shows_the_goal_cost_plot_metrics_and_compares_runs(studio, page):
    from tactile_studio.control.records import list_runs

    mpc = next(r for r in list_runs(studio.state.runs_dir) if r.name.startswith("mpc-"))
    page.get_by_role("tab", name="Review").click()
    page.get_by_role("button", name="Refresh").click()
    page.get_by_label("Recording").click()
    page.get_by_role("option", name=f"run: {mpc.name} · mpc_plus → goal-001").click()
    expect(page.locator("li", has_text="goal: goal-001").first).to_be_visible()
    expect(page.locator("li", has_text="final L2 to the goal").first).to_contain_text(" mm")
    for label in ("Cost per step", "This run's distance to the goal"):
        plot = page.locator(f'xpath=//*[normalize-space(text())="{label}"]/following::img[1]')
        expect(plot).to_be_visible()
        assert plot.evaluate("img => img.naturalWidth") >= 600
    assert studio.panels["review"].distance_plot.visible
    shot(page, "goals_review.png")
    # the comparison follows the run's goal: both runs, side by side
    table = page.locator("table", has_text="centroid")
    expect(table.first).to_contain_text("mpc_plus")
    assert table.first.locator("tbody tr").count() == 2
    finals = page.locator('xpath=//*[normalize-space(text())="Goal and final frames"]/following::img[1]')
    finals.scroll_into_view_if_needed()
    expect(finals).to_be_visible()
    time.sleep(0.3)
    shot(page, "goals_compare.png")
    page.locator('xpath=//*[normalize-space(text())="Distance to the goal per step"]/following::img[1]') \
        .scroll_into_view_if_needed()
    shot(page, "goals_compare_plot.png")


def _png(path: Path, rgb: np.ndarray) -> Path:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path


def test_an_upload_is_previewed_and_a_goal_only_when_accepted(studio, page, tmp_path):
    page.get_by_role("tab", name="Goals").click()
    noise = _png(tmp_path / "noise.png", np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8))
    upload_goal(page, noise)
    expect(page.locator("p", has_text="passed the checks").first).to_be_visible()
    expect(page.locator("li", has_text="may not be a tactile frame").first).to_be_visible()
    preview = page.locator('xpath=//*[normalize-space(text())="Uploaded image (not a goal yet)"]/following::img[1]')
    expect(preview).to_be_visible()
    assert studio.state.active_goal == "goal-001" and not (studio.state.goals_dir / "noise.json").exists()
    preview.scroll_into_view_if_needed()
    shot(page, "goals_upload.png")
    page.get_by_role("button", name="Use as goal").click()
    wait_until(lambda: studio.state.active_goal == "noise", what="the accepted upload to become active")
    expect(page.locator("p", has_text="last upload").first).to_contain_text("saved as goal noise")
    # a file over the cap is refused as soon as the browser announces it
    big = tmp_path / "huge.png"
    big.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(33 * 2**20))
    upload_goal(page, big)
    expect(page.locator("p", has_text="Upload refused").first).to_contain_text("before they are received")
    assert not (studio.state.goals_dir / "huge.json").exists()
    page.get_by_label("Active goal").click()
    page.get_by_role("option", name="goal-001", exact=True).click()
    wait_until(lambda: studio.state.active_goal == "goal-001", what="goal-001 to be active again")


def test_a_ball_goal_is_not_offered_on_the_stick(studio, context, workspace):
    stick = start_studio("sim:stick", workspace)
    pg = context.new_page()
    try:
        pg.set_default_timeout(WAIT_MS)
        pg.goto(stick.url)
        pg.get_by_role("button", name="STOP").wait_for()
        pg.get_by_role("tab", name="Goals").click()
        summary = pg.locator("p", has_text="Goals:").first
        expect(summary).to_contain_text("0 saved for this rig (stick); active: none")
        expect(pg.locator("p", has_text="goal(s) of other tasks hidden").first).to_contain_text("ball: 2")
        assert stick.panels["goals"].active.options == ("(none)",) and stick.state.active_goal is None
        expect(pg.locator("p", has_text="No active goal").first).to_be_visible()
        shot(pg, "goals_stick.png")
        pg.get_by_role("tab", name="Jobs").click()
        pg.get_by_role("button", name="Run MPC").click()
        expect(pg.get_by_text("no active goal: capture or select one").first).to_be_visible()
        assert stick.runner.status.state == "idle"
    finally:
        pg.close()
        stick.close()
