"""The live view follows a collection on a simulated rig, in a real browser (issue 25, item 7).

Debian's chromium driven by playwright, as in ``test_studio_browser.py``. A collection of 30
episodes is started in the Jobs tab on the studio's simulated ball; it runs on its own simulated
world, so before this change the live view stood still (the studio's rig never moves). While it
runs, the live view must show the collection's frames (the "Sensor (native)" picture changes)
and "Collection: episode i of 30, step s, force F N", the episode moving on; cancelled, the live
view goes back to the studio's rig. Screenshot: ``/tmp/live_collection.png``.
"""

from __future__ import annotations

import re

import pytest

from tactile_studio.studio.app import Studio, StudioConfig
from tests.browser import live_picture, playwright_api, studio_in_browser  # skips this module without a browser
from tests.support import free_port, wait_until

expect = playwright_api.expect
WAIT_MS = 90_000  # a busy shared machine
EPISODES = 30
LINE = re.compile(rf"Collection: episode (\d+) of {EPISODES}, step \d+, force \d+\.\d\d N")


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    s = Studio(StudioConfig(rig="sim:ball", port=free_port(), workspace=tmp_path_factory.mktemp("ws"))).start()
    yield s
    s.close()


@pytest.fixture(scope="module")
def page(studio, tmp_path_factory):
    with studio_in_browser(studio.url, tmp_path_factory.mktemp("chromium-profile"), WAIT_MS) as pg:
        yield pg


def _sensor_src(page) -> str:
    """The live picture on show, as a data URL of its canvas."""
    return live_picture(page, "Sensor (native)").evaluate("canvas => canvas.toDataURL()")


def _episode_shown(page) -> int | None:
    line = page.get_by_text(LINE).first
    if not line.count():
        return None
    match = LINE.search(line.inner_text())
    return int(match.group(1)) if match else None


def test_the_live_view_follows_a_collection(studio, page):
    expect(page.get_by_text("Force:").first).to_be_visible()
    before = _sensor_src(page)
    page.get_by_role("tab", name="Jobs").click()
    episodes = page.get_by_label("Episodes")
    episodes.fill(str(EPISODES))
    episodes.press("Enter")
    dataset = page.locator('xpath=//label[normalize-space()="Dataset"]/following::input[1]')
    dataset.fill("watched")
    dataset.press("Enter")
    page.get_by_role("button", name="Start collection").click()
    expect(page.get_by_text(LINE).first).to_be_visible()
    first = wait_until(lambda: _episode_shown(page), timeout_s=WAIT_MS / 1000, what="the collection's line")
    assert _sensor_src(page) != before  # the collection's frame, not the studio's still rig
    later = wait_until(lambda: (k := _episode_shown(page)) is not None and k > first and k, timeout_s=WAIT_MS / 1000,
                       what="the live view to follow the collection into a later episode")
    assert studio.runner.status.running and studio.runner.status.kind == "collect"
    page.screenshot(path="/tmp/live_collection.png")
    page.get_by_role("button", name="Cancel job").click()
    wait_until(lambda: not studio.runner.status.running, timeout_s=WAIT_MS / 1000, what="the job to end")
    expect(page.get_by_text(LINE)).to_have_count(0)
    expect(page.get_by_text("Force:").first).to_be_visible()
    assert later > first
