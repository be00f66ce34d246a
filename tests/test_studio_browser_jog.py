"""Jogging in a real browser (Debian's chromium driven by playwright): hold a button, hold a key,
run into the force limit and the travel box's edge, lower until contact.

One studio (simulated ball rig) and one page serve the module; the tests run in file order.
The 3D view is hidden and the live view runs at 10 fps: headless Chromium draws WebGL in
software (SwiftShader), which on a shared 2-core machine makes every interaction slow. Holds
on such a busy page, with the 3D view on and the CPU loaded, are test_studio_browser_jog_busy.py's.
"""

from __future__ import annotations

import re
import threading
import time

import pytest

from tactile_studio.studio.app import Studio, StudioConfig  # noqa: E402
from tactile_studio.studio.jog import KEYS_STATUS_ID  # noqa: E402
from tests.browser import chromium_context, playwright_api, studio_page  # skips this module without a browser
from tests.support import free_port, wait_until  # noqa: E402
from tests.test_studio_browser import ARTIFACTS, readout  # noqa: E402

WAIT_MS = 30_000
LIVE_FPS = 10.0  # the live view's rate here: fewer frames to encode and decode on the shared cores
HIDE_SCENE = "canvas:not(#stand-in-3d-view) { display: none !important }"  # viser's 3D view
TOASTS_CLICK_THROUGH = ".mantine-Notifications-root, .mantine-Notification-root { pointer-events: none !important }"


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    s = Studio(StudioConfig(rig="sim:ball", port=free_port(), workspace=tmp_path_factory.mktemp("ws"),
                            fps=LIVE_FPS)).start()
    notes: list[tuple[float, str, str]] = []
    notify = s.state.notify

    def recording(title, body, level="info", **where):
        notes.append((time.monotonic(), title, body))
        notify(title, body, level, **where)

    s.state.notify = recording  # the motion worker's notices, with when they came
    s.notes = notes
    releases: list[tuple[float, float]] = []  # (when the server got a release, stage x then)
    wire = s.panels["jog"].wire  # the page's presses come by the jog wire (studio/jogwire.py)
    message = wire.message

    def recording_message(token, event, *args, **kwargs):
        if event == "up":
            releases.append((time.monotonic(), float(s.state.rig.stage.position_mm[0])))
        return message(token, event, *args, **kwargs)

    wire.message = recording_message
    s.releases = releases
    yield s
    s.close()


@pytest.fixture(scope="module")
def page(studio, tmp_path_factory):
    with chromium_context(tmp_path_factory.mktemp("chromium-profile")) as context:
        pg = studio_page(context, studio.url, WAIT_MS, ready_button="Lower until contact")
        pg.add_style_tag(content=TOASTS_CLICK_THROUGH)
        pg.scene_style = pg.add_style_tag(content=HIDE_SCENE)
        yield pg


def stage_mm(studio):
    return studio.state.rig.stage.position_mm.copy()


def set_input(page, label: str, value) -> None:
    box = page.locator(f'xpath=//label[normalize-space()="{label}"]/following::input[not(@type="hidden")][1]')
    box.fill(str(value))
    box.press("Enter")


def set_feed(studio, page, feed_mm_min: float) -> None:
    set_input(page, "Feed (mm/min)", feed_mm_min)
    wait_until(lambda: studio.panels["jog"].feed.value == feed_mm_min, what=f"the feed to be {feed_mm_min}")


def go_to(studio, page, x, y, z) -> None:
    for i, v in enumerate((x, y, z)):
        box = page.locator('xpath=//label[normalize-space()="Target (mm)"]/following::input[not(@type="hidden")]').nth(i)
        box.fill(str(v))
        box.press("Enter")
    wait_until(lambda: studio.panels["jog"].target.value == (x, y, z), what="the target to arrive")
    page.get_by_role("button", name="Go to").click()
    wait_until(lambda: studio.state.motion_idle() and abs(stage_mm(studio) - (x, y, z)).max() < 0.05,
               what=f"the stage at {(x, y, z)}")


def pointer_over(page, locator) -> None:
    box = locator.bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)


def hold_button(studio, page, label: str, seconds: float, every_s: float = 0.05):
    """Press a jog button with the mouse for ``seconds``; returns [(t, position)] sampled meanwhile,
    t in seconds after the press (``trace[0][0] == 0``; ``trace.t0_s``: the press, monotonic)."""
    button = page.get_by_role("button", name=label, exact=True)
    pointer_over(page, button)
    trace = []
    t0 = time.monotonic()
    page.mouse.down()
    while time.monotonic() - t0 < seconds:
        trace.append((time.monotonic() - t0, stage_mm(studio)))
        time.sleep(every_s)
    page.mouse.up()
    return Trace(trace, t0)


class Trace(list):
    def __init__(self, items, t0_s: float):
        super().__init__(items)
        self.t0_s = t0_s


def wait_still(studio, timeout_s: float = 10.0):
    """Wait until the motion worker is idle and the stage no longer moves; returns where it is."""
    wait_until(studio.state.motion_idle, timeout_s, "the motion worker to finish")
    time.sleep(0.1)
    return stage_mm(studio)


def test_the_keyboard_script_installs_and_says_so(page):
    status = page.locator(f"#{KEYS_STATUS_ID}")
    playwright_api.expect(status).to_have_text("Keyboard jogging is on", timeout=WAIT_MS)
    playwright_api.expect(page.get_by_text("PgUp PgDn Z", exact=False)).to_be_visible()


def test_a_held_button_jogs_continuously_and_stops_on_release(studio, page):
    set_feed(studio, page, 300.0)  # 5 mm/s
    x0 = wait_still(studio)[0]
    studio.releases.clear()
    trace = hold_button(studio, page, "+X", 2.0)
    wait_until(lambda: studio.releases, what="the release to reach the server")
    t_release, x_release = studio.releases[-1]
    end = wait_still(studio)
    xs = [(t, p[0]) for t, p in trace]
    at = lambda s: max((x for t, x in xs if t <= s), default=x0)  # noqa: E731
    moved, after = end[0] - x0, end[0] - x_release
    held_s = t_release - trace.t0_s  # from the press to the release reaching the server
    print(f"hold at 300 mm/min: x +{at(1.0) - x0:.2f} mm at 1 s, +{at(1.5) - x0:.2f} at 1.5 s; {moved:.2f} mm "
          f"in all, {held_s:.2f} s from press to release at the server (5 mm/s after the 0.4 s that make a "
          f"hold: {5 * (held_s - 0.4):.2f} mm); {after:.3f} mm after the release")
    assert at(1.9) > at(1.0) + 1.0 and x_release - x0 > 3.0, xs  # advancing while held: not one 1 mm step
    assert moved <= 5.0 * held_s  # never faster than the feed
    assert abs(after) < 0.5  # stopped at the release: 0.1 s at 5 mm/s
    wait_until(lambda: abs(readout(page)[0] - end[0]) < 0.05, what="the readout to show where the jog stopped")


def test_a_held_key_jogs_and_a_tapped_key_steps(studio, page):
    page.mouse.click(1200, 880)  # on the Jog tab's blank bottom: not the 3D view, and out of the feed field
    y0 = wait_still(studio)[1]
    page.keyboard.down("ArrowUp")
    time.sleep(1.5)
    page.keyboard.up("ArrowUp")
    y1 = wait_still(studio)[1]
    assert y1 - y0 > 1.5, (y0, y1)  # a jog at 5 mm/s, not one 1 mm step
    page.keyboard.press("ArrowDown")  # a tap: one step of the chosen size (1 mm)
    wait_until(lambda: abs(stage_mm(studio)[1] - (y1 - 1.0)) < 0.02, what="a 1 mm step down in y")
    y2 = y1 - 1.0
    # Keys in a field are the field's: ArrowUp in the target's x box changes the box, not the stage.
    target_x = page.locator('xpath=//label[normalize-space()="Target (mm)"]/following::input[not(@type="hidden")]').first
    target_x.click()
    page.keyboard.press("ArrowUp")
    time.sleep(0.5)
    assert abs(wait_still(studio)[1] - y2) < 0.02
    # With the pointer over the 3D view (a canvas) the arrow keys are its camera's, and do not jog.
    # The real view stays hidden (see the module docstring): a plain canvas stands in for it.
    page.evaluate("""() => { const c = document.createElement("canvas"); c.id = "stand-in-3d-view";
        c.style.cssText = "position: fixed; left: 400px; top: 300px; width: 200px; height: 200px; z-index: 9999";
        document.body.appendChild(c); }""")
    try:
        page.mouse.click(1200, 880)  # out of the field again
        pointer_over(page, page.locator("#stand-in-3d-view"))
        page.keyboard.press("ArrowUp")
        time.sleep(1.0)
        assert abs(wait_still(studio)[1] - y2) < 0.02
    finally:
        page.evaluate("() => document.getElementById('stand-in-3d-view').remove()")


def test_a_jog_past_the_edge_stops_at_it_with_a_notice(studio, page):
    go_to(studio, page, 10.0, 0.0, 8.5)  # above the ball, clear of it
    set_feed(studio, page, 2400.0)  # 40 mm/s: 4 mm to the edge
    hold_button(studio, page, "+X", 1.5)
    assert wait_still(studio)[0] == pytest.approx(14.0, abs=0.02)
    playwright_api.expect(page.get_by_text("stopped at the edge of the travel box (x 14.000 mm)")).to_be_visible()
    # a step past the edge is clamped to it, not refused
    page.get_by_role("button", name="-X", exact=True).click()  # a 1 mm step
    wait_until(lambda: abs(stage_mm(studio)[0] - 13.0) < 0.02, what="x 13")
    page.get_by_label("Step (mm)").click()
    page.get_by_role("option", name="6", exact=True).click()
    wait_until(lambda: studio.panels["jog"].step.value == "6", what="the 6 mm step")
    page.get_by_role("button", name="+X", exact=True).click()
    wait_until(lambda: abs(stage_mm(studio)[0] - 14.0) < 0.02, what="x clamped to 14")
    playwright_api.expect(page.get_by_text("the step would leave the travel box: stopped at its edge (x 14.000 mm)")
                          ).to_be_visible()
    page.get_by_label("Step (mm)").click()
    page.get_by_role("option", name="1", exact=True).click()


def test_lower_until_contact_stops_at_the_set_force(studio, page):
    go_to(studio, page, 0.0, 0.0, 8.5)
    set_input(page, "Contact force (N)", 0.5)
    wait_until(lambda: studio.panels["jog"].contact.value == 0.5, what="the contact force")
    page.get_by_role("button", name="Lower until contact").click()
    playwright_api.expect(page.get_by_text(re.compile(r"touching at z 6\.\d+ mm"))).to_be_visible(timeout=WAIT_MS)
    # The set 0.5 N stopped the descent (the contact test held twice in a row). What the load cell
    # reads once the carriage is still is not that: the ball settles into the yielding gel's dimple
    # (0.5 -> 0.32 N within 0.05 s of the stop; on the plate it stays, 0.65 -> 0.59), and in so light
    # a press the reading flickers with the gel's 20 ms updates (0.1 to 0.66 N seen; docs/yielding-gel.md,
    # "Left to do"). So: in the ball, and not pressed on past the set force.
    force = studio.state.rig.force_n()
    assert force < 1.0, force
    # the ball's top is at z = 7; the yielding gel takes a ball's 0.5 N about 0.55 mm deep (K pi d^2 (R - d/3))
    assert 6.3 < stage_mm(studio)[2] < 7.0
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / ".gitignore").write_text("*\n")  # test output, never committed
    jog_panel = page.locator(".mantine-Paper-root", has=page.get_by_role("button", name="+X", exact=True)).first
    jog_panel.screenshot(path=str(ARTIFACTS / "studio_jog.png"))  # the panel only: the 3D view is hidden


def test_a_held_minus_z_stops_at_the_force_limit(studio, page):
    set_feed(studio, page, 300.0)
    peak = []
    done = threading.Event()

    def watch():
        while not done.is_set():
            peak.append(studio.state.rig.force_n())
            time.sleep(0.005)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        hold_button(studio, page, "-Z", 2.5)  # 0.6 mm past contact is 6 N; at 5 mm/s that is well in 2.5 s
        wait_still(studio)
    finally:
        done.set()
        watcher.join()
    print(f"-Z held into the ball: peak {max(peak):.2f} N seen by a 200 Hz watcher, now {peak[-1]:.2f} N")
    assert any(t == "Stage" and "reached the limit 6 N" in body for _, t, body in studio.notes), studio.notes
    assert max(peak) <= 6.3 and peak[-1] < 4.6  # stopped at the limit, then backed off
    playwright_api.expect(page.get_by_text(re.compile("reached the limit 6 N")).first).to_be_visible()
