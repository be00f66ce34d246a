"""Jogging from a busy page in a real browser (Debian's chromium driven by playwright): the 3D
view on and drawn in software (``--disable-gpu``), the live view at the studio's 30 fps, and the
CPU loaded by busy processes that the test starts for the hold's duration.

Before the jog wire (studio/jogwire.py) such a page starved its timers, and with them viser's
"still held" messages: a 3.9 s hold of +Y moved 1 mm before the deadman stopped it. Now a hold
jogs its whole length at the feed, stops soon after the release, and stops at once when the
page closes mid-hold.
"""

from __future__ import annotations

import threading
import time

import pytest

from tactile_studio.studio.app import Studio, StudioConfig
from tactile_studio.studio.jog import HOLD_START_S
from tests.browser import chromium_context  # skips this module without a browser
from tests.support import cpu_load, free_port, wait_until

WAIT_MS = 120_000  # a page drawing its first scene in software on a loaded machine takes a while
LOAD_PROCESSES = 2  # busy processes: one per core of the 2-core machine this was written on
FEED_MM_MIN = 300.0  # 5 mm/s
HOLD_S = 3.0
START_MM = (-12.0, 0.0, 8.5)  # 26 mm of travel ahead in +x: the hold never reaches the edge
# While held, the stage travels feed x (hold - HOLD_START_S): a press becomes a hold after 0.4 s.
DISTANCE_TOLERANCE = 0.15  # of that distance, either way (measured: 1.7 % short, the jog's start)
# A page busy drawing a frame in software handles the release when that frame ends; the studio
# stops the stage as soon as it hears of it. Its longest frames with 3 busy processes on this 2-core
# machine: 0.22-0.35 s (viser's shadows, which the studio turns off: 0.41-0.69 s, and CI saw 1.3 s).
STOP_WITHIN_S = 1.0  # from letting the mouse button go to the stage standing still
SERVER_STOP_WITHIN_S = 0.5  # from the release reaching the studio to the stage standing still
# A page closed mid-hold: its worker's messages stop when chromium tears it down (a busy page's
# teardown takes 0.6 s), and the studio stops the stage at its websocket's close or at the deadman,
# 0.5 s after the page's last message, whichever comes first.
SILENT_STOP_WITHIN_S = 0.55  # from the page's last message reaching the studio: the deadman, and 50 ms to halt
CLOSE_STOP_WITHIN_S = 1.0  # from chromium saying the page is closed


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    s = Studio(StudioConfig(rig="sim:ball", port=free_port(), workspace=tmp_path_factory.mktemp("ws"))).start()
    yield s
    s.close()


@pytest.fixture(scope="module")
def context(tmp_path_factory):
    with chromium_context(tmp_path_factory.mktemp("chromium-profile")) as ctx:
        yield ctx


def open_page(studio, context):
    """A new page on the studio, its jog wire running, with the 3D view on (it is never hidden here)."""
    before = set(studio.server.get_clients())
    page = context.new_page()
    page.set_default_timeout(WAIT_MS)
    page.goto(studio.url)
    page.get_by_role("button", name="+X", exact=True).wait_for()
    assert page.locator("canvas:not([aria-label])").last.is_visible()  # the 3D view (the live pictures are labelled)
    jog = studio.panels["jog"]
    wait_until(lambda: any(jog.wire.carries(c) for c in set(studio.server.get_clients()) - before),
               timeout_s=WAIT_MS / 1000, what="the page's jog wire to say hello")
    return page


@pytest.fixture(scope="module")
def page(studio, context):
    return open_page(studio, context)


class StageTrace:
    """The stage's x, sampled every 5 ms in a thread while the block runs: [(monotonic s, x mm)]."""

    def __init__(self, studio):
        self.studio, self.samples = studio, []
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._done.is_set():
            self.samples.append((time.monotonic(), float(self.studio.state.rig.stage.position_mm[0])))
            time.sleep(0.005)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._done.set()
        self._thread.join()

    def x_at(self, t_s: float) -> float:
        return max(((t, x) for t, x in self.samples if t <= t_s), default=self.samples[0])[1]

    def stopped_at(self) -> float:
        """When x last changed (more than 1 micrometre from its final value)."""
        final = self.samples[-1][1]
        moving = [t for t, x in self.samples if abs(x - final) > 1e-3]
        return moving[-1] if moving else self.samples[0][0]


def start_at(studio, position_mm) -> float:
    studio.panels["jog"].feed.value = FEED_MM_MIN
    studio.state.post_move_to(position_mm)
    wait_until(lambda: studio.state.motion_idle() and abs(studio.state.rig.stage.position_mm[0] - position_mm[0]) < 0.01,
               timeout_s=30, what=f"the stage at {position_mm}")
    return float(studio.state.rig.stage.position_mm[0])


def press(page, label: str):
    box = page.get_by_role("button", name=label, exact=True).bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    t = time.monotonic()
    page.mouse.down()
    return t


def test_a_hold_on_a_busy_page_jogs_at_the_feed_and_stops_soon_after_the_release(studio, page):
    x0 = start_at(studio, START_MM)
    releases = []  # when the release reached the studio
    wire = studio.panels["jog"].wire
    message = wire.message

    def recording(token, event, *args, **kwargs):
        if event == "up":
            releases.append(time.monotonic())
        return message(token, event, *args, **kwargs)

    wire.message = recording
    try:
        with cpu_load(LOAD_PROCESSES), StageTrace(studio) as trace:
            t_down = press(page, "+X")
            time.sleep(HOLD_S - (time.monotonic() - t_down))
            t_up = time.monotonic()
            page.mouse.up()
            wait_until(studio.state.motion_idle, 30, "the jog to end")
            time.sleep(0.3)
    finally:
        wire.message = message
    held_mm = trace.x_at(t_up) - x0
    expected = FEED_MM_MIN / 60.0 * (t_up - t_down - HOLD_START_S)
    stop_s, server_stop_s = trace.stopped_at() - t_up, trace.stopped_at() - releases[-1]
    print(f"{HOLD_S:g} s hold of +X at {FEED_MM_MIN:g} mm/min, 3D view on, {LOAD_PROCESSES} busy processes: "
          f"{held_mm:.2f} mm while held, expected {expected:.2f} mm (5 mm/s after the {HOLD_START_S:g} s that make "
          f"a hold); after the mouse let go, the release reached the studio in {releases[-1] - t_up:.2f} s and the "
          f"stage stood still in {stop_s:.2f} s ({trace.samples[-1][1] - trace.x_at(t_up):.2f} mm on)")
    assert abs(held_mm - expected) <= DISTANCE_TOLERANCE * expected, (held_mm, expected)
    assert stop_s < STOP_WITHIN_S and server_stop_s < SERVER_STOP_WITHIN_S


def test_closing_a_busy_page_mid_hold_stops_the_jog_at_once(studio, context, page):
    x0 = start_at(studio, START_MM)
    other = open_page(studio, context)
    heard = []  # (when, token) of every message from a page's worker
    wire = studio.panels["jog"].wire
    message = wire.message

    def recording(token, event, *args, **kwargs):
        heard.append((time.monotonic(), token, event))
        return message(token, event, *args, **kwargs)

    wire.message = recording
    try:
        with cpu_load(LOAD_PROCESSES), StageTrace(studio) as trace:
            press(other, "+X")
            wait_until(lambda: studio.state.rig.stage.position_mm[0] > x0 + 2.0, 15, "the hold to jog 2 mm")
            t_close = time.monotonic()
            other.close()  # returns once the page is gone: a busy page takes chromium a while to tear down
            t_closed = time.monotonic()
            wait_until(studio.state.motion_idle, 30, "the jog to end")
            time.sleep(0.3)
    finally:
        wire.message = message
    token = next(t for _, t, e in heard if e == "down")  # the closed page's
    last_heard = max(t for t, tok, _ in heard if tok == token)
    stop_s = trace.stopped_at() - t_closed
    print(f"page closed mid-hold ({LOAD_PROCESSES} busy processes): chromium took {t_closed - t_close:.2f} s to "
          f"close it; the stage stood still {stop_s:.2f} s after that, {trace.stopped_at() - last_heard:.2f} s after "
          f"the page's last message reached the studio, {trace.samples[-1][1] - trace.x_at(t_close):.2f} mm after "
          "the close began")
    assert trace.stopped_at() - last_heard < SILENT_STOP_WITHIN_S
    assert stop_s < CLOSE_STOP_WITHIN_S
