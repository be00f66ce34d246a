"""The Review tab plays a recording back with a time slider, in a real browser (issue 25, item 7).

Debian's chromium driven by playwright, as in ``test_studio_browser_compare.py``. The workspace
is made before the studio opens: a dataset of one synthetic episode with native frames and known
values (``tests/test_studio_playback.py``: x = k mm and force k/2 N at step k), and a centroid
run of two steps on the simulated ball (no native frames). Moving the "Time step" slider must
show that step's numbers and its frame (the native 128x96 one for the episode; the 48x64 one,
said to be upscaled, for the run). Screenshot: ``/tmp/review_time_slider.png``.
"""

from __future__ import annotations

import re
import time

import pytest

from tactile_studio.studio.app import Studio, StudioConfig
from tests.browser import playwright_api, studio_in_browser  # skips this module without a browser
from tests.support import ball_goal_and_runs, free_port, wait_until
from tests.test_studio_playback import synthetic_dataset

expect = playwright_api.expect
WAIT_MS = 90_000  # a busy shared machine


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("workspace")
    synthetic_dataset(root / "datasets" / "known", native=True)
    ball_goal_and_runs(root, {"centroid-a": 11})
    return root


@pytest.fixture(scope="module")
def page(workspace, tmp_path_factory):
    studio = Studio(StudioConfig(rig="sim:ball", port=free_port(), workspace=workspace)).start()
    try:
        with studio_in_browser(studio.url, tmp_path_factory.mktemp("chromium-profile"), WAIT_MS) as pg:
            yield pg
    finally:
        studio.close()


def _frame_width(page, width: int) -> None:
    """Wait until the "Frame at this step" picture is ``width`` px wide as drawn (the size its expand button
    opens it at)."""
    image = page.locator('xpath=//*[normalize-space(text())="Frame at this step"]/following::img[1]')
    expect(image).to_be_visible()
    wait_until(lambda: image.evaluate("img => img.naturalWidth") == width, timeout_s=WAIT_MS / 1000,
               what=f"the frame at this step to be {width} px wide")


def _time_slider(page):
    """The thumb of the slider labelled "Time step" (the first slider after that label)."""
    return page.locator("xpath=//*[normalize-space(text())='Time step']/following::*[@role='slider'][1]")


def _slide_to(page, step: int) -> None:
    thumb = _time_slider(page)
    current = int(thumb.get_attribute("aria-valuenow"))
    thumb.focus()
    for _ in range(abs(step - current)):
        thumb.press("ArrowRight" if step > current else "ArrowLeft")
    expect(thumb).to_have_attribute("aria-valuenow", str(step))


def test_the_time_slider_plays_an_episode_with_its_native_frames(page):
    page.get_by_role("tab", name="Review").click()
    page.get_by_label("Recording").click()
    page.get_by_role("option", name="dataset: known").click()
    expect(page.get_by_text("step 0 of episode 0 (steps 0-5)").first).to_be_visible()
    _slide_to(page, 3)
    expect(page.get_by_text(re.compile(r"step 3 of episode 0 \(steps 0-5\), position \(3\.00, 0\.00, -0\.30\) mm, "
                                       r"force 1\.50 N, action \(\+1\.00, \+0\.00, -0\.10\) mm")).first).to_be_visible()
    expect(page.get_by_text("full size: the native 128x96 frames recorded with this episode").first).to_be_visible()
    _frame_width(page, 128)
    plots = page.locator('xpath=//*[normalize-space(text())="Force, position and action"]/following::img[1]')
    expect(plots).to_be_visible()
    assert plots.evaluate("img => img.naturalWidth") == 600  # three plots of 600 px, one above the other
    time.sleep(0.3)
    page.screenshot(path="/tmp/review_time_slider.png", full_page=True)


def test_the_time_slider_plays_a_run(page):
    page.get_by_label("Recording").click()
    page.get_by_role("option", name=re.compile(r"^run: centroid-a")).click()
    expect(page.get_by_text(re.compile(r"step \d of run centroid-a \(steps 0-2\)")).first).to_be_visible()
    _slide_to(page, 2)
    expect(page.get_by_text(re.compile(r"step 2 of run centroid-a \(steps 0-2\).*no action \(the last frame\)"))
           .first).to_be_visible()
    expect(page.get_by_text("full size: the 48x64 frame upscaled").first).to_be_visible()
    _frame_width(page, 64 * 4)
