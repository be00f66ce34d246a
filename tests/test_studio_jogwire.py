"""The jog wire without a browser (taps, holds, stalls, closed tabs, on the page's clock), a
closed tab's jog on viser's own path, and the 3D view's throttle while things move.

The wire in a real, busy browser is in test_studio_browser_jog_busy.py; its route behind the
Origin check in test_studio_security.py.
"""

from __future__ import annotations

import re
import time
from html import unescape
from types import SimpleNamespace

import numpy as np
import pytest

from tactile_studio.rig import Limits
from tactile_studio.studio.jog import HOLD_START_S, PressTracker
from tactile_studio.studio.jogwire import TICK_S, JogWire
from tactile_studio.studio.motion import Jog
from tactile_studio.studio.stage3d import MOVING_SCENE_HZ, SceneThrottle, Stage3D
from tactile_studio.studio.state import Sample
from tests.test_jog import Recorder

TOKEN_RE = re.compile(r'const token = "([^"]+)"')


def token_of(page_html: str) -> str:
    return TOKEN_RE.search(unescape(page_html)).group(1)


@pytest.fixture
def wire():
    """A JogWire with one wired tab (client 7); returns (wire, recorder, its token)."""
    rec = Recorder()
    w = JogWire(rec.start, rec.step, hold_start_s=HOLD_START_S, status_id="status")
    token = token_of(w.page_html(7))
    assert not w.carries(7)  # until its script says hello, the tab's viser messages count
    assert w.message(token, "hello")[0] == 204 and w.carries(7) and not w.carries(8)
    return w, rec, token


def hold(w, token, label, seconds, period_s=TICK_S):
    """What the worker sends for a press of ``seconds``: down, held every period from HOLD_START_S, up."""
    w.message(token, "down", label)
    t = HOLD_START_S
    while t < seconds:
        w.message(token, "held", label, t)
        t += period_s
    w.message(token, "up", label, seconds)


def test_a_tap_is_one_step_and_a_hold_is_one_jog_and_no_step(wire):
    w, rec, token = wire
    hold(w, token, "+X", 0.25)
    w.message(token, "click", "+X")  # the click that follows a tap's pointerup
    w.message(token, "click", "-Y")  # a click without a press: Enter on the focused button
    assert rec.steps == [(7, "+X"), (7, "-Y")] and rec.jogs == []
    w.message(token, "down", "+Z")
    w.message(token, "held", "+Z", HOLD_START_S)
    assert len(rec.jogs) == 1 and not rec.jogs[0].released
    for i in range(20):
        w.message(token, "held", "+Z", HOLD_START_S + (i + 1) * TICK_S)
    assert len(rec.jogs) == 1  # kept alive, never a train of jogs
    w.message(token, "up", "+Z", 2.5)
    w.message(token, "click", "+Z")
    assert rec.jogs[0].released and rec.steps == [(7, "+X"), (7, "-Y")]


def test_tap_or_hold_is_the_pages_clock_not_when_the_messages_came(wire):
    w, rec, token = wire
    # a busy server: a 0.3 s tap whose messages all arrive a second apart is still a tap
    w.message(token, "down", "+X", now_s=0.0)
    w.message(token, "up", "+X", 0.3, now_s=1.0)
    w.message(token, "click", "+X", now_s=2.0)
    assert rec.steps == [(7, "+X")] and rec.jogs == []
    # a press released at 0.45 s whose "held" came too late to start a jog: neither a step nor a jog
    w.message(token, "down", "+Y")
    w.message(token, "up", "+Y", 0.45)
    w.message(token, "click", "+Y")
    assert rec.steps == [(7, "+X")] and rec.jogs == []
    # an up without its down (a lost message) is judged by its own duration
    w.message(token, "up", "-X", 0.1)
    w.message(token, "click", "-X")
    assert rec.steps == [(7, "+X"), (7, "-X")]


def test_a_stalled_hold_is_stopped_by_the_deadman_and_goes_on_when_the_messages_come_back():
    jogs, steps = [], []

    def start(key):
        jogs.append(Jog(0, 1, 600.0, deadman_s=0.05))
        return jogs[-1]

    w = JogWire(start, steps.append, hold_start_s=HOLD_START_S, status_id="status")
    token = token_of(w.page_html(7))
    w.message(token, "down", "+X")
    w.message(token, "held", "+X", 0.4)
    time.sleep(0.08)  # no "held" for longer than the deadman
    assert jogs[0].should_stop() and jogs[0].deadman_fired
    w.message(token, "held", "+X", 1.5)  # the user still holds: the jog goes on
    assert len(jogs) == 2 and not jogs[1].should_stop()
    w.message(token, "up", "+X", 1.6)
    w.message(token, "click", "+X")
    assert jogs[1].released and steps == []


def test_closing_or_leaving_a_tab_stops_its_jog_at_once_and_voids_its_token(wire):
    w, rec, token = wire
    other = token_of(w.page_html(8))
    w.message(other, "hello")
    for t in (token, other):
        w.message(t, "down", "+X")
        w.message(t, "held", "+X", 0.5)
    mine, theirs = rec.jogs
    w.message(token, "gone")  # the page's pagehide: it is closing or navigating away
    assert mine.released and not theirs.released
    w.client_gone(8)  # the other tab's websocket closed
    assert theirs.released and not w.carries(8)
    assert w.message(other, "held", "+X", 0.6)[0] == 403 and len(rec.jogs) == 2


def test_the_wire_refuses_unknown_pages_and_malformed_messages(wire):
    w, rec, token = wire
    assert w.message("not-a-token", "down", "+X")[0] == 403
    assert w.handle_query(f"t={token}&e=down&b=%2BW")[0] == 400  # not a jog button
    assert w.handle_query(f"t={token}&e=held&b=%2BX&ms=nan")[0] == 400  # a NaN would compare as "held long"
    assert w.handle_query(f"t={token}&e=jump&b=%2BX")[0] == 400
    assert w.handle_query(f"t={token}&e=down&b=%2BX")[0] == 204
    assert w.handle_query(f"t={token}&e=held&b=%2BX&ms=450")[0] == 204
    assert len(rec.jogs) == 1 and rec.steps == []


def test_the_slowest_visible_tab_sets_the_page_frame_rate(wire):
    w, rec, token = wire
    other = token_of(w.page_html(8))
    assert w.slowest_fps() is None
    w.message(token, "fps", fps=50.0, now_s=10.0)
    w.message(other, "fps", fps=4.0, now_s=10.0)
    assert w.slowest_fps(now_s=11.0) == 4.0
    w.message(other, "fps", fps=-1.0, now_s=11.0)  # that tab is hidden: it draws nothing, and that is fine
    assert w.slowest_fps(now_s=11.5) == 50.0
    assert w.slowest_fps(now_s=20.0) is None  # old reports are no longer the pages'


def test_a_closed_tab_stops_its_jog_on_viser_s_own_path_too():
    rec = Recorder()
    presses = PressTracker(rec.start, rec.step)
    for i in range(10):
        presses.hold((3, "+X"), i / 15)
        presses.hold((4, "+X"), i / 15)
    presses.drop(3)
    assert rec.jogs[0].released and not rec.jogs[1].released


# -- the 3D view's throttle ------------------------------------------------------------------------
def test_the_throttle_backs_off_at_once_on_a_slow_page_and_relaxes_slowly():
    th = SceneThrottle()
    assert th.period_s == pytest.approx(1 / MOVING_SCENE_HZ)
    th.observe(60.0, 0.0)
    assert th.period_s == pytest.approx(1 / MOVING_SCENE_HZ)
    th.observe(2.0, 1.0)  # a page at 2 fps: one update every 2 s
    assert th.period_s == pytest.approx(2.0)
    th.observe(0.0, 2.0)  # a blocked page: the longest period
    assert th.period_s == pytest.approx(th.max_period_s)
    th.observe(60.0, 3.0)  # recovered because the scene backed off: not racing again at once
    assert th.period_s == pytest.approx(th.max_period_s)
    th.observe(60.0, 2.0 + th.relax_after_s)
    assert th.period_s == pytest.approx(th.max_period_s / 2)


class FakeNode(SimpleNamespace):
    def on_update(self, callback):
        return callback


class FakeScene:
    """Just enough of viser's scene for Stage3D: every add_* gives a node that records what was set."""

    def __init__(self):
        self.nodes = {}
        self.lights = None  # what configure_default_lights was given

    def set_up_direction(self, direction):
        pass

    def configure_default_lights(self, enabled=True, cast_shadow=True):
        self.lights = {"enabled": enabled, "cast_shadow": cast_shadow}

    def __getattr__(self, name):
        if not name.startswith("add_"):
            raise AttributeError(name)

        def add(node_name, *args, **kwargs):
            node = FakeNode(name=node_name, position=kwargs.get("position", (0.0, 0.0, 0.0)), visible=True)
            self.nodes[node_name] = node
            return node
        return add


def sample(x_mm: float, moving: bool) -> Sample:
    return Sample(frame=None, background=None, position_mm=np.array([x_mm, 0.0, 8.0]),
                  stage_state="moving" if moving else "idle", force_n=None)


def test_a_moving_scene_follows_at_the_throttled_rate_and_ends_at_the_true_position(monkeypatch):
    state = SimpleNamespace(limits=Limits((-14.0, 14.0), (-14.0, 14.0), (4.5, 30.0)), task="ball", start_mm=None)
    stage = Stage3D(FakeScene(), state)
    stage.page_fps = lambda: 2.0  # a page drawing 2 frames a second
    clock = [100.0]
    monkeypatch.setattr("tactile_studio.studio.stage3d.time.monotonic", lambda: clock[0])
    shown = []
    x = 0.0
    for _ in range(150):  # 5 s of a jog at 5 mm/s, sampled at 30 Hz
        x += 5.0 / 30
        clock[0] += 1 / 30
        stage.update(sample(x, moving=True))
        xcar_x_mm = stage.xcar.position[0] / 0.1
        if not shown or shown[-1] != xcar_x_mm:
            shown.append(xcar_x_mm)
    assert 2 <= len(shown) <= 4  # the first pose, then one every 2 s (30 Hz before the throttle)
    clock[0] += 1 / 30
    stage.update(sample(x, moving=False))  # stopped: the true final pose at once, whatever the throttle
    assert stage.xcar.position[0] / 0.1 == pytest.approx(x)


def test_the_scene_casts_no_shadows():
    """A page drawing the 3D view in software waits for each frame, and a jog's release waits with
    it: viser's shadows doubled that wait (stage3d.py's docstring), so the studio turns them off."""
    scene = FakeScene()
    Stage3D(scene, SimpleNamespace(limits=Limits((-14.0, 14.0), (-14.0, 14.0), (4.5, 30.0)), task="ball", start_mm=None))
    assert scene.lights == {"enabled": True, "cast_shadow": False}
