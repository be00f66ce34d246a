"""The machine's state in a real browser (Debian's chromium driven by playwright): the badge, the
controls a stop disables and the one action that lifts it, and go-to targets outside the travel box.

One studio (simulated ball rig) and one page serve the module; the tests run in file order.
"""

from __future__ import annotations

import time

import pytest

from tactile_studio.studio.app import Studio, StudioConfig  # noqa: E402
from tactile_studio.studio.machine import BADGE_ID  # noqa: E402
from tests.browser import chromium_context, playwright_api, studio_page  # skips this module without a browser
from tests.support import free_port, wait_until  # noqa: E402
from tests.test_studio_browser import ARTIFACTS  # noqa: E402

WAIT_MS = 30_000
HIDE_SCENE = "canvas { display: none !important }"  # the 3D view: software WebGL starves the page's timers here
MOVING = ("+X", "-X", "+Y", "-Y", "+Z", "-Z", "Lower until contact", "Go to", "Home")  # Home: off when Locked


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    s = Studio(StudioConfig(rig="sim:ball", port=free_port(), workspace=tmp_path_factory.mktemp("ws"), fps=10.0)).start()
    yield s
    s.close()


@pytest.fixture(scope="module")
def context(tmp_path_factory):
    with chromium_context(tmp_path_factory.mktemp("chromium-profile")) as ctx:
        yield ctx


@pytest.fixture(scope="module")
def page(studio, context):
    pg = studio_page(context, studio.url, WAIT_MS, ready_button="Lower until contact")
    pg.add_style_tag(content=HIDE_SCENE)
    return pg


def badge(page):
    return page.locator(f"#{BADGE_ID}")


def button(page, label):
    return page.get_by_role("button", name=label, exact=True)


def test_the_badge_says_idle_and_every_control_works(page):
    playwright_api.expect(badge(page)).to_have_attribute("data-state", "Idle", timeout=WAIT_MS)
    playwright_api.expect(badge(page).locator(".tactile-badge")).to_have_text("Idle")
    for label in MOVING:
        playwright_api.expect(button(page, label)).to_be_enabled()


def test_stop_locks_disables_the_moving_controls_and_names_unlock(studio, page):
    page.get_by_role("button", name="STOP").click()
    playwright_api.expect(badge(page)).to_have_attribute("data-state", "Locked", timeout=WAIT_MS)
    playwright_api.expect(badge(page)).to_contain_text("STOP was pressed")
    playwright_api.expect(badge(page)).to_contain_text("Press Unlock to move again")
    playwright_api.expect(badge(page)).to_contain_text("Recent stops and alarms (1)")
    for label in MOVING:
        playwright_api.expect(button(page, label)).to_be_disabled()
    playwright_api.expect(page.get_by_text("Jog and Go to are off")).to_be_visible()
    playwright_api.expect(button(page, "Unlock")).to_be_enabled()
    # The keys press the same buttons: while they are off, a key says why and moves nothing.
    x0 = float(studio.state.rig.stage.position_mm[0])
    page.mouse.click(1200, 880)
    page.keyboard.press("ArrowRight")
    playwright_api.expect(page.get_by_text("Keyboard jogging is off while the machine is stopped: press Unlock")
                          ).to_be_visible()
    time.sleep(0.5)
    assert studio.state.motion_idle() and float(studio.state.rig.stage.position_mm[0]) == x0
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / ".gitignore").write_text("*\n")
    page.screenshot(path=str(ARTIFACTS / "studio_locked.png"))


def test_unlock_lifts_it(studio, page):
    button(page, "Unlock").click()
    playwright_api.expect(badge(page)).to_have_attribute("data-state", "Idle", timeout=WAIT_MS)
    for label in MOVING:
        playwright_api.expect(button(page, label)).to_be_enabled()
    playwright_api.expect(page.get_by_text("Jog and Go to are off")).to_be_hidden()
    x0 = float(studio.state.rig.stage.position_mm[0])
    button(page, "-X").click()  # a 1 mm step
    wait_until(lambda: abs(float(studio.state.rig.stage.position_mm[0]) - (x0 - 1.0)) < 0.05, what="x to move")


def test_a_jog_shows_jog_on_the_badge(studio, page):
    states = set()
    button(page, "+Y").hover()
    page.mouse.down()
    deadline = time.monotonic() + 1.5
    while time.monotonic() < deadline:
        states.add(badge(page).get_attribute("data-state"))
        time.sleep(0.05)
    page.mouse.up()
    wait_until(studio.state.motion_idle, what="the jog to end")
    assert "Jog" in states, states
    playwright_api.expect(badge(page)).to_have_attribute("data-state", "Idle", timeout=WAIT_MS)


def target_boxes(page):
    return page.locator('xpath=//label[normalize-space()="Target (mm)"]/following::input[not(@type="hidden")]')


def test_the_go_to_fields_follow_the_stage_while_idle(studio, page):
    wait_until(studio.state.motion_idle, what="the jog to end")
    here = [round(float(v), 3) for v in studio.state.rig.stage.position_mm]
    for i in range(3):  # the jog above moved it: the fields show where it is, not where it started
        playwright_api.expect(target_boxes(page).nth(i)).to_have_value(f"{here[i]:g}", timeout=WAIT_MS)


def test_a_go_to_outside_the_travel_box_is_refused_not_clamped(studio, page):
    before = studio.state.rig.stage.position_mm.copy()
    for i, v in enumerate((50, -50, 2)):
        box = target_boxes(page).nth(i)
        box.fill(str(v))
        box.press("Enter")
    wait_until(lambda: studio.panels["jog"].target.value == (50.0, -50.0, 2.0), what="the typed target")
    button(page, "Go to").click()
    playwright_api.expect(page.get_by_text("Go to (50, -50, 2) mm is outside the travel box: x 50 is above the box's 14; "
                                           "y -50 is below the box's -14; z 2 is below the box's 4.5",
                                           exact=False)).to_be_visible(timeout=WAIT_MS)
    wait_until(studio.state.motion_idle, what="the refusal")
    assert abs(studio.state.rig.stage.position_mm - before).max() < 1e-6  # nothing moved
    assert studio.panels["jog"].target.value == (50.0, -50.0, 2.0)  # the typed target stays, to correct it
    playwright_api.expect(badge(page)).to_have_attribute("data-state", "Idle")


def test_two_tabs_see_each_other_and_their_shared_step(studio, page, context):
    playwright_api.expect(page.get_by_text("1 browser tab connected")).to_be_visible(timeout=WAIT_MS)
    other = context.new_page()
    try:
        other.set_default_timeout(WAIT_MS)
        other.goto(studio.url)
        other.add_style_tag(content=HIDE_SCENE)
        button(other, "Lower until contact").wait_for(timeout=3 * WAIT_MS)  # a second page on 2 busy cores
        for tab in (page, other):
            playwright_api.expect(tab.get_by_text("2 browser tabs connected")).to_be_visible(timeout=WAIT_MS)
        other.get_by_label("Step (mm)").click()
        other.get_by_role("option", name="6", exact=True).click()
        wait_until(lambda: studio.panels["jog"].step.value == "6", what="the 6 mm step")
        # the first tab shows the shared value and is told who changed it; the tab that changed it is not
        playwright_api.expect(page.get_by_label("Step (mm)")).to_have_value("6", timeout=WAIT_MS)
        playwright_api.expect(page.get_by_text("another tab set the step to 6 mm")).to_be_visible(timeout=WAIT_MS)
        time.sleep(0.5)
        assert other.get_by_text("another tab set the step to 6 mm").count() == 0
    finally:
        other.close()
    playwright_api.expect(page.get_by_text("1 browser tab connected")).to_be_visible(timeout=WAIT_MS)
