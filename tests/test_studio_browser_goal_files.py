"""Goal files in a real browser (Debian's chromium driven by playwright): Delete moves a goal to the
trash and Undo brings it back; an upload is named; a refused upload (too small, not an image)
clears the previous preview and its "Use as goal", so a stale image cannot be saved.

One studio (simulated ball rig, a temporary workspace) and one page serve the module; the tests
run in file order.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from tactile_studio.studio.app import Studio, StudioConfig  # noqa: E402
from tests.browser import (  # skips this module without a browser
    chromium_context,
    playwright_api,
    studio_page,
    upload_goal,
)
from tests.support import free_port, wait_until  # noqa: E402

expect = playwright_api.expect
WAIT_MS = 30_000
HIDE_SCENE = "canvas { display: none !important }"


@pytest.fixture(scope="module", autouse=True)
def patient_assertions():
    """playwright's assertions wait 5 s by default: a click on the shared machine can take longer."""
    expect.set_options(timeout=WAIT_MS)
    yield
    expect.set_options(timeout=None)


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    s = Studio(StudioConfig(rig="sim:ball", port=free_port(), workspace=tmp_path_factory.mktemp("ws"), fps=10.0)).start()
    yield s
    s.close()


@pytest.fixture(scope="module")
def page(studio, tmp_path_factory):
    with chromium_context(tmp_path_factory.mktemp("chromium-profile")) as context:
        pg = studio_page(context, studio.url, WAIT_MS)
        pg.add_style_tag(content=HIDE_SCENE)
        pg.get_by_role("tab", name="Goals").click()
        yield pg


def png(path: Path, rgb: np.ndarray) -> Path:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path


def preview(page):
    return page.locator('xpath=//*[normalize-space(text())="Uploaded image (not a goal yet)"]/following::img[1]')


def goal_files(studio) -> set[str]:
    return {p.name for p in studio.state.goals_dir.glob("*") if p.is_file()}


def test_an_upload_is_saved_under_the_name_typed(studio, page, tmp_path):
    frame = studio.state.sample().background.copy()
    frame[100:140, 140:180] //= 2  # a patch, as a contact makes
    upload_goal(page, png(tmp_path / "first try.png", frame))
    expect(preview(page)).to_be_visible(timeout=WAIT_MS)
    name = page.locator('xpath=//label[normalize-space()="Goal name"]/following::input[1]')
    expect(name).to_have_value("first-try")  # from the file name
    name.fill("pressed-centre")
    name.press("Enter")
    wait_until(lambda: studio.panels["goals"].upload_name.value == "pressed-centre", what="the typed name")
    page.get_by_role("button", name="Use as goal").click()
    wait_until(lambda: studio.state.active_goal == "pressed-centre", what="the named goal to be active")
    assert {"pressed-centre.png", "pressed-centre.json", "pressed-centre_48x64.png"} <= goal_files(studio)


def test_delete_moves_the_goal_to_the_trash_and_undo_brings_it_back(studio, page):
    before = {n: (studio.state.goals_dir / n).read_bytes() for n in goal_files(studio)}
    page.get_by_text("Rename or delete the active goal").click()
    page.get_by_role("button", name="Delete", exact=True).click()
    undo = page.get_by_role("button", name="Undo delete of pressed-centre")
    expect(undo).to_be_visible(timeout=WAIT_MS)
    expect(page.get_by_text("moved to .trash/ in the goals folder").first).to_be_visible()
    assert studio.state.active_goal is None and goal_files(studio) == set()
    trashed = [p for p in (studio.state.goals_dir / ".trash").rglob("*") if p.is_file()]
    assert {p.name for p in trashed} == set(before)  # nothing lost
    undo.click()
    wait_until(lambda: studio.state.active_goal == "pressed-centre", what="the goal to come back")
    expect(undo).to_be_hidden()
    assert {n: (studio.state.goals_dir / n).read_bytes() for n in goal_files(studio)} == before


@pytest.mark.parametrize(("bad", "why"), [
    ("tiny", "is 8x8 px; a goal image must be at least 64x48 px"),
    ("text", "not an image"),
])
def test_a_refused_upload_clears_the_previous_preview(studio, page, tmp_path, bad, why):
    upload_goal(page, png(tmp_path / "good.png", studio.state.sample().background))
    expect(preview(page)).to_be_visible(timeout=WAIT_MS)
    expect(page.get_by_role("button", name="Use as goal")).to_be_visible()
    if bad == "tiny":
        path = png(tmp_path / "tiny.png", np.full((8, 8, 3), 128, np.uint8))
    else:
        path = tmp_path / "notes.png"
        path.write_bytes(b"hello, I am a text file")
    upload_goal(page, path)
    expect(page.locator("p", has_text="Upload refused").first).to_contain_text(why, timeout=WAIT_MS)
    expect(preview(page)).to_be_hidden()
    expect(page.get_by_role("button", name="Use as goal")).to_be_hidden()
    assert studio.panels["goals"].pending is None  # nothing left that could be saved
    assert not any(n.startswith("good") for n in goal_files(studio))


Z_INDEX_JS = """() => {
  const n = document.querySelector('.mantine-Notifications-root');
  const m = document.querySelector('.mantine-Modal-inner');
  return [n ? Number(getComputedStyle(n).zIndex) : null, m ? Number(getComputedStyle(m).zIndex) : null];
}"""


def test_an_enlarged_image_is_not_covered_by_the_toasts(studio, page):
    image = page.locator('xpath=//*[normalize-space(text())="Active goal"]/following::img[1]')
    image.hover()
    page.locator("button:has(svg.tabler-icon-maximize)").first.click()
    expect(page.locator(".mantine-Modal-content")).to_be_visible()
    studio.state.notify("A notice", "it arrives while the picture is enlarged", "info")
    expect(page.get_by_text("it arrives while the picture is enlarged")).to_be_attached()
    toasts, modal = page.evaluate(Z_INDEX_JS)
    assert toasts < modal, (toasts, modal)  # under the modal, not on top of it
    page.keyboard.press("Escape")
    expect(page.locator(".mantine-Modal-content")).to_be_hidden()
    toasts, _ = page.evaluate(Z_INDEX_JS)
    assert toasts >= 400  # viser's own stacking again once the modal is closed
