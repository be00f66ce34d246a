"""Jogging without a browser: taps and holds, the deadman, continuous jogs on the simulator and
on a fake GRBL board (one ``$J=`` line, then 0x85), the force and image limits, the travel
box's edge, and lower until contact."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from tactile_studio.errors import ContactLimitError, StageAlarmError, StageLimitError
from tactile_studio.rig import open_rig
from tactile_studio.rig.base import JoggingStage, Rig, jog_feed
from tactile_studio.rig.contact import contact_test, guarded_stage, lower_until_contact
from tactile_studio.rig.grbl import GrblConfig, GrblStage
from tactile_studio.rig.guard import GuardedStage
from tactile_studio.rig.guard_config import GuardConfig
from tactile_studio.rig.sim.world import _trapezoid
from tactile_studio.studio.jog import HOLD_HZ, HOLD_START_MESSAGES, KEYBOARD_JS, PressTracker, keyboard_html
from tactile_studio.studio.motion import JOG_DEADMAN_S, Jog
from tactile_studio.studio.state import StudioState
from tests.fakes import ContactSensor, FakeStage
from tests.fakes.grbl_device import FakeGrbl

PERIOD_S = 1.0 / HOLD_HZ


# -- taps and holds ---------------------------------------------------------------------------------
class Recorder:
    """start_jog / step callbacks for a PressTracker; the jogs are real Jog handles."""

    def __init__(self):
        self.jogs: list[Jog] = []
        self.steps: list[tuple] = []

    def start(self, key) -> Jog:
        self.jogs.append(Jog(0, 1, 600.0))
        return self.jogs[-1]

    def step(self, key) -> None:
        self.steps.append(key)


def tracker():
    rec = Recorder()
    return PressTracker(rec.start, rec.step), rec


def press(presses, key, t0, n, period=PERIOD_S):
    """n hold messages from t0 at ``period``; returns the time of the last one."""
    for i in range(n):
        presses.hold(key, t0 + i * period)
    return t0 + (n - 1) * period


def test_a_tap_is_one_step_and_a_click_without_hold_messages_too():
    presses, rec = tracker()
    press(presses, ("c", "+X"), 0.0, 2)  # a 0.1 s click: two hold messages, then the click
    presses.release(("c", "+X"))
    presses.release(("c", "+Y"))  # no hold messages at all (Enter on a focused button)
    assert rec.steps == [("c", "+X"), ("c", "+Y")] and rec.jogs == []


def test_a_hold_is_one_jog_from_press_to_release_and_no_step():
    presses, rec = tracker()
    key = ("c", "-Z")
    t = press(presses, key, 0.0, HOLD_START_MESSAGES)
    assert rec.jogs == []  # 0.33 s: not a hold yet
    t = press(presses, key, t + PERIOD_S, 30)  # 2 s more of holding
    assert len(rec.jogs) == 1 and not rec.jogs[0].released  # one jog, kept alive, never a train
    presses.release(key)
    assert rec.jogs[0].released and rec.steps == []


def test_late_hold_messages_of_a_busy_browser_are_neither_a_click_nor_a_train():
    presses, rec = tracker()
    key = ("c", "+X")
    # a browser that manages only 4 Hz: 4 messages over 0.75 s are a hold (not 1 mm steps)
    t = press(presses, key, 0.0, 4, period=0.25)
    assert len(rec.jogs) == 1
    # bunched messages arriving after a stall longer than the deadman: the jog was ended by the
    # deadman; the flow coming back resumes it, and the release makes no step
    t += JOG_DEADMAN_S + 0.1
    presses.hold(key, t)
    presses.hold(key, t + 0.01)
    assert len(rec.jogs) == 2 and rec.jogs[0].released and not rec.jogs[1].released
    presses.hold(key, t + 0.01 + JOG_DEADMAN_S + 0.1)  # stalls again, and then the click
    presses.release(key)
    assert rec.steps == [] and all(j.released for j in rec.jogs)


def test_a_quick_click_whose_messages_arrive_late_is_still_one_step():
    presses, rec = tracker()
    key = ("c", "+Y")
    presses.hold(key, 0.0)
    presses.hold(key, 0.9)  # the second message of a 0.1 s click, 0.9 s late
    presses.release(key)
    assert rec.steps == [key] and rec.jogs == []


def test_a_lost_release_does_not_swallow_the_next_press_and_browsers_do_not_mix():
    presses, rec = tracker()
    press(presses, ("a", "+X"), 0.0, 20)  # a hold whose release never comes (pointercancel)
    assert len(rec.jogs) == 1
    press(presses, ("b", "+X"), 0.5, 2)  # another browser tab taps +X meanwhile
    presses.release(("b", "+X"))
    assert rec.steps == [("b", "+X")] and not rec.jogs[0].released
    press(presses, ("a", "+X"), 10.0, 2)  # much later, a tap in the first tab
    presses.release(("a", "+X"))
    assert rec.steps == [("b", "+X"), ("a", "+X")] and rec.jogs[0].released


def test_the_deadman_stops_a_jog_that_is_not_kept_alive():
    jog = Jog(0, 1, 600.0, deadman_s=0.05)
    assert not jog.should_stop()
    time.sleep(0.03)
    jog.keep_alive()
    time.sleep(0.03)
    assert not jog.should_stop()
    time.sleep(0.06)
    assert jog.should_stop() and jog.deadman_fired and not jog.released
    with pytest.raises(ValueError):
        Jog(3, 1, 600.0)


def test_the_keyboard_script_is_one_escaped_attribute_that_presses_the_buttons():
    markup = keyboard_html()
    assert markup.count("onerror=") == 1 and "<script" not in markup
    assert '"' not in markup.split('onerror="')[1].split('"')[0]  # the script is escaped into the attribute
    for key in ("ArrowRight", "ArrowLeft", "ArrowUp", "ArrowDown", "PageUp", "PageDown"):
        assert key in markup
    assert "Keyboard jogging is off" in markup  # what shows until (unless) the script runs
    assert "pointerdown" in KEYBOARD_JS and ".click()" in KEYBOARD_JS  # it presses the jog buttons, nothing else


# -- the rig layer -----------------------------------------------------------------------------------
def test_the_jog_profile_cruises_at_the_feed():
    profile = _trapezoid(10.0, 10.0, 500.0, 0.002)  # 10 mm at 10 mm/s, 500 mm/s^2
    assert profile[-1] == pytest.approx(1.0) and np.all(np.diff(profile) >= 0)
    speed = np.diff(profile) * 10.0 / 0.002
    assert speed.max() == pytest.approx(10.0, rel=1e-3)
    assert len(profile) * 0.002 == pytest.approx(1.0 + 10.0 / 500.0, abs=0.004)  # 1 s cruise + the ramps
    short = _trapezoid(0.01, 10.0, 500.0, 0.002)  # too short to reach the feed: a triangle
    assert short[-1] == pytest.approx(1.0) and np.diff(short * 0.01).max() / 0.002 < 10.0


def test_feeds_are_checked_and_capped():
    assert jog_feed(600, 2400.0) == 600.0 and jog_feed(5000.0, 2400.0) == 2400.0
    for bad in (0, -1.0, float("nan"), float("inf"), True, "600"):
        with pytest.raises(StageLimitError):
            jog_feed(bad, 2400.0)


@pytest.fixture
def sim():
    rig = open_rig("sim:ball:ideal")  # jog mechanics; the gel relaxes on the bench level
    rig.world.config.realtime = True  # as in the studio: a jog takes wall-clock time
    yield rig
    rig.close()


def stop_after(seconds: float):
    done = threading.Event()
    threading.Timer(seconds, done.set).start()
    return done.is_set


def test_a_sim_jog_moves_at_the_feed_and_halts_when_told(sim):
    stage = sim.stage
    assert isinstance(stage, JoggingStage) and stage.max_feed_mm_min == 2400.0
    x0 = stage.position_mm[0]
    t0 = time.monotonic()
    arrived = stage.jog_watched(-14.0, 0.0, 8.5, feed_mm_min=300.0, stop_when=stop_after(1.0))
    assert not arrived and stage.state == "idle"
    elapsed = time.monotonic() - t0
    assert elapsed == pytest.approx(1.0, abs=0.3)
    assert x0 - stage.position_mm[0] == pytest.approx(5.0 * elapsed, abs=1.0)  # 5 mm/s
    assert stage.jog_watched(-14.0, 0.0, 8.5, feed_mm_min=9999.0, stop_when=lambda: False)  # capped, arrives
    assert stage.position_mm[0] == pytest.approx(-14.0, abs=0.02)


def test_stop_during_a_sim_jog_locks_the_stage(sim):
    threading.Timer(0.3, sim.stage.stop).start()
    with pytest.raises(StageAlarmError):
        sim.stage.jog_watched(14.0, 0.0, 8.5, feed_mm_min=300.0, stop_when=lambda: False)
    assert sim.stage.state == "locked"


def test_a_guarded_sim_jog_down_stops_at_the_force_limit_and_backs_off(sim):
    guard = guarded_stage(sim)
    peaks = []
    seen = guard.force_n
    guard.force_n = lambda: peaks.append(seen()) or peaks[-1]
    with pytest.raises(ContactLimitError, match="force .* reached the limit 6 N"):
        guard.jog_watched(0.0, 0.0, 4.5, feed_mm_min=600.0, stop_when=lambda: False)
    assert 5.8 <= max(peaks) <= 6.3, max(peaks)  # a check every 0.045 mm of travel: 0.15 N apart
    assert sim.force_n() < 4.6 and sim.stage.state == "idle"  # backed off to 3/4 of the limit


class JoggingFakeStage(FakeStage):
    """A FakeStage with a continuous jog: it creeps toward the target, asking stop_when every every_mm."""

    max_feed_mm_min = 1000.0

    def __init__(self, **kw):
        super().__init__(**kw)
        self.jogs = 0

    def jog_watched(self, x, y, z, *, feed_mm_min, stop_when, every_mm=float("inf")):
        self.jogs += 1
        start, target = self.position_mm, self.limits.check((x, y, z))
        step = min(every_mm, 0.01)
        n = max(1, int(np.ceil(np.linalg.norm(target - start) / step)))
        for i in range(1, n + 1):
            self._pos = start + (target - start) * i / n
            if stop_when():
                return False
        return True


def test_a_guarded_jog_without_force_stops_at_the_image_limit_on_the_way_down():
    stage = JoggingFakeStage(start=(0.0, 0.0, 0.0))
    sensor = ContactSensor(stage, contact_z_mm=-2.0, gain=40.0)
    guard = GuardedStage(stage, sensor, GuardConfig(max_deviation=60.0))
    with pytest.raises(ContactLimitError, match="image deviation"):
        guard.jog_watched(0.0, 0.0, -10.0, feed_mm_min=600.0, stop_when=lambda: False)
    assert stage.jogs == 1 and -3.8 < stage.position_mm[2] < -3.4  # 60 levels at 40 per mm below -2
    # sideways and up are never blocked by the image
    assert guard.jog_watched(5.0, 0.0, stage.position_mm[2], feed_mm_min=600.0, stop_when=lambda: False)
    assert guard.jog_watched(5.0, 0.0, 0.0, feed_mm_min=600.0, stop_when=lambda: False)


def test_a_stage_that_cannot_jog_gets_guarded_sub_steps_with_the_release_between():
    stage = FakeStage(start=(0.0, 0.0, 0.0))
    guard = GuardedStage(stage, ContactSensor(stage, gain=0.0), GuardConfig(step_mm=0.5))
    calls = []
    assert not guard.jog_watched(10.0, 0.0, 0.0, feed_mm_min=600.0, stop_when=lambda: len(calls) > 3
                                 or calls.append(1))
    assert len(stage.moves) == 4 and stage.position_mm[0] == pytest.approx(2.0)


def test_lower_until_contact_on_the_sim_stops_at_the_set_force(sim):
    guard = guarded_stage(sim)
    z = lower_until_contact(guard, contact_test(sim, force_n=0.5, deviation_levels=6.0), feed_mm_min=120.0)
    assert z is not None and 6.7 < z < 7.0  # the ball's top is at z = 7
    assert 0.5 <= sim.force_n() < 0.8
    assert lower_until_contact(guard, lambda: False, feed_mm_min=120.0, cancel=lambda: True) is None


# -- GRBL: one $J= line, then 0x85 ---------------------------------------------------------------------
FAST = dict(boot_wait_s=0.0, connect_timeout_s=2.0, command_timeout_s=1.0, poll_interval_s=0.02,
            stop_timeout_s=1.0, motion_margin_s=2.0, feed_mm_min=6000.0)


@pytest.fixture
def grbl(tmp_path):
    with FakeGrbl(tmp_path / "ttyGRBL") as device, GrblStage(GrblConfig(port=device.port, **FAST)) as stage:
        yield device, stage


def jog_lines(device) -> list[str]:
    return [line for line in device.lines if line.startswith("$J=")]


def test_a_grbl_jog_is_one_line_and_a_cancel(grbl):
    device, stage = grbl
    assert isinstance(stage, JoggingStage) and stage.max_feed_mm_min == 6000.0  # the slowest axis, $112
    before = len(jog_lines(device))
    t0 = time.monotonic()
    arrived = stage.jog_watched(-100.0, 0.0, 0.0, feed_mm_min=600.0, stop_when=stop_after(0.8))
    assert not arrived and stage.state == "idle"
    lines = jog_lines(device)[before:]
    assert lines == ["$J=G53 G90 G21 X-100.000 Y0.000 Z0.000 F600.0"]
    assert device.realtime.count(0x85) == 1
    x = stage.position_mm[0]
    assert -10.0 * (time.monotonic() - t0) - 0.5 < x < -10.0 * 0.5  # 10 mm/s for ~0.8 s (less on a busy machine)
    assert stage.jog_watched(-3.0, 0.0, 0.0, feed_mm_min=600.0, stop_when=lambda: False)  # arrives
    assert stage.position_mm[0] == pytest.approx(-3.0, abs=0.01) and device.realtime.count(0x85) == 1


def test_a_checked_grbl_jog_is_slowed_and_fed_in_short_blended_segments(grbl):
    device, stage = grbl
    before = len(jog_lines(device))
    assert stage.jog_watched(0.0, 0.0, -1.0, feed_mm_min=6000.0, stop_when=lambda: False, every_mm=0.25)
    lines = jog_lines(device)[before:]
    # v*dt + v^2/(2a) = 0.25 mm at a = 2000 mm/s^2 ($122), dt = 20 ms: v = 11 mm/s
    feeds = {float(line.rsplit("F", 1)[1]) for line in lines}
    assert len(feeds) == 1
    v = feeds.pop() / 60.0
    assert v * 0.02 + v * v / (2 * 2000.0) == pytest.approx(0.25, abs=0.002)
    zs = [float(line.split(" Z")[1].split(" ")[0]) for line in lines]
    segment_mm = max(0.25 / 2, v / 50)  # half the check spacing, or 20 ms of travel
    assert zs == sorted(zs, reverse=True) and zs[-1] == -1.0 and len(lines) == math.ceil(1.0 / segment_mm - 1e-9)
    # blended in GRBL's planner: no stop at each segment (a host that falls behind by two
    # segments, 40 ms, lets the machine stop and start again, which a loaded test machine may do)
    assert device.jogs_started < len(lines) / 2


def test_a_stalled_host_cannot_run_a_checked_grbl_jog_far_past_its_last_check(grbl):
    device, stage = grbl
    calls, at_stall = [], []

    def stop_when():  # the host freezes for 1 s in the middle of the descent, then sees the limit
        calls.append(1)
        if len(calls) == 15:
            at_stall.append(device.pos[2])
            time.sleep(1.0)
            return True
        return False

    assert not stage.jog_watched(0.0, 0.0, -20.0, feed_mm_min=600.0, stop_when=stop_when, every_mm=0.25)
    overrun = at_stall[0] - stage.position_mm[2]
    segment_mm = max(0.25 / 2, 10.0 / 50)  # 20 ms at 10 mm/s
    assert overrun <= 2 * segment_mm + 0.05, overrun  # two segments ahead; 1 s at 10 mm/s would have been 10 mm


def test_stop_during_a_grbl_jog_locks(grbl):
    device, stage = grbl
    threading.Timer(0.3, stage.stop).start()
    with pytest.raises(StageAlarmError):
        stage.jog_watched(-100.0, 0.0, 0.0, feed_mm_min=600.0, stop_when=lambda: False)
    assert stage.state == "locked"


# -- the studio's motion worker ------------------------------------------------------------------------
def studio_state(rig, tmp_path):
    state = StudioState(rig, tmp_path)
    notes: list[tuple[str, str, str]] = []
    state.set_notify_sink(lambda title, body, level: notes.append((title, body, level)))
    return state, notes


@pytest.fixture
def sim_studio(sim, tmp_path):
    """The studio's state on the simulated ball rig, and the notices it posts."""
    state, notes = studio_state(sim, tmp_path)
    yield state, notes
    state.close()


def keep_alive_for(jog: Jog, seconds: float) -> None:
    """What the browser's hold messages do: keep the jog alive at HOLD_HZ."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        jog.keep_alive()
        time.sleep(PERIOD_S)


def hold_until_it_stops(jog: Jog, timeout_s: float) -> None:
    """A user holding the button until the jog stops by itself (a limit, an edge, contact)."""
    deadline = time.monotonic() + timeout_s
    while not jog.ended.is_set() and time.monotonic() < deadline:
        jog.keep_alive()
        time.sleep(PERIOD_S)


def settle(state, timeout_s=10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not state.motion_idle() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert state.motion_idle()


def test_a_held_jog_moves_until_released_and_stops_at_once(sim, sim_studio):
    state, notes = sim_studio
    stage = sim.stage
    x0 = stage.position_mm[0]
    jog = state.post_jog(0, -1, 300.0)  # -X at 5 mm/s
    t0 = time.monotonic()
    keep_alive_for(jog, 2.0)
    x_mid = stage.position_mm[0]
    jog.release()
    t_release = time.monotonic()
    x_release = stage.position_mm[0]
    jog.ended.wait(5.0)
    stopped_s = time.monotonic() - t_release
    settle(state)
    x_end = stage.position_mm[0]
    moved = x0 - x_end
    elapsed = t_release - t0
    print(f"held {elapsed:.2f} s at 300 mm/min: moved {moved:.2f} mm (expected {5 * elapsed:.2f}); "
          f"{abs(x_end - x_release):.3f} mm and {stopped_s * 1000:.0f} ms after the release")
    assert x_mid < x0 - 5.0  # advancing during the hold
    assert moved == pytest.approx(5.0 * elapsed, abs=1.5)
    assert abs(x_end - x_release) < 0.2 and stopped_s < 0.3
    assert not jog.deadman_fired and notes == []


def test_a_jog_whose_browser_goes_quiet_stops_by_itself(sim, sim_studio):
    state, notes = sim_studio
    jog = state.post_jog(1, 1, 300.0)
    t0 = time.monotonic()
    assert jog.ended.wait(5.0)  # nobody keeps it alive, nobody releases it
    assert time.monotonic() - t0 < JOG_DEADMAN_S + 0.5
    assert jog.deadman_fired and notes[-1][0] == "Jog stopped"
    assert 0.5 < sim.stage.position_mm[1] < 5.0 * (JOG_DEADMAN_S + 0.5)


def test_a_held_jog_down_stops_at_the_force_limit(sim, sim_studio):
    state, notes = sim_studio
    jog = state.post_jog(2, -1, 600.0)
    hold_until_it_stops(jog, 10.0)
    assert jog.ended.is_set()
    assert any(t == "Stage" and "reached the limit 6 N" in body for t, body, _ in notes), notes
    assert sim.force_n() < 4.6 and sim.stage.position_mm[2] > 5.0  # backed off above the ball


def test_jogs_and_steps_stop_at_the_edge_of_the_travel_box(sim, sim_studio):
    state, notes = sim_studio
    jog = state.post_jog(0, 1, 2400.0)
    hold_until_it_stops(jog, 5.0)
    assert sim.stage.position_mm[0] == pytest.approx(14.0, abs=0.02)
    assert notes[-1][:2] == ("Travel limit", "the jog stopped at the edge of the travel box (x 14.000 mm)")
    state.post_jog(0, 1, 600.0)  # at the edge already
    settle(state)
    assert "already at the edge" in notes[-1][1]
    state.post_move_by((-6.0, 0.0, 0.0))
    state.post_move_by((0.0, 12.0, 0.0))  # a step past the y edge: clamped, not refused
    settle(state)
    np.testing.assert_allclose(sim.stage.position_mm[:2], [8.0, 12.0], atol=0.03)
    state.post_move_by((0.0, 6.0, 0.0))
    settle(state)
    assert sim.stage.position_mm[1] == pytest.approx(14.0, abs=0.02)
    assert notes[-1][:2] == ("Travel limit", "the step would leave the travel box: stopped at its edge (y 14.000 mm)")
    here = sim.stage.position_mm.copy()
    state.post_move_to((-20.0, 0.0, 40.0))  # a go-to outside: refused whole, never clamped
    settle(state)
    np.testing.assert_allclose(sim.stage.position_mm, here, atol=1e-9)
    assert notes[-1][:2] == ("Target refused", "Go to (-20, 0, 40) mm is outside the travel box: x -20 is below "
                             "the box's -14; z 40 is above the box's 30 (box x -14..14, y -14..14, z 4.5..30 mm). "
                             "Nothing moved (GRBL refuses such a target too: error:15)")


def test_lower_until_contact_in_the_studio_and_stop_during_it(sim, sim_studio):
    state, notes = sim_studio
    state.post_lower_until_contact(force_n=1.0, deviation_levels=6.0, feed_mm_min=120.0)
    settle(state)
    assert notes[-1][0] == "Contact" and 1.0 <= sim.force_n() < 1.4, notes
    state.post_move_by((0.0, 0.0, 1.5))
    settle(state)
    probe = state.post_lower_until_contact(force_n=1.0, deviation_levels=6.0, feed_mm_min=60.0)
    time.sleep(0.4)
    state.emergency_stop()  # STOP halts the probe at once
    assert probe.ended.wait(2.0)
    assert sim.stage.state == "locked" and sim.force_n() < 0.05


# -- the studio on a fake GRBL board: the image is the contact test --------------------------------------
@pytest.fixture
def grbl_studio(tmp_path, grbl):
    device, stage = grbl
    stage.move_to(-50.0, -50.0, -10.0)
    sensor = ContactSensor(stage, contact_z_mm=-12.0, gain=40.0)
    state, notes = studio_state(Rig(stage, sensor, spec="fake-grbl"), tmp_path)
    try:
        yield state, device, notes
    finally:
        state.close()


def test_a_held_button_on_grbl_is_one_jog_line_and_jog_cancel_on_release(grbl_studio):
    state, device, notes = grbl_studio
    stage = state.rig.stage
    steps = []
    presses = PressTracker(lambda key: state.post_jog(0, -1, 600.0), steps.append)
    lines0, x0 = len(jog_lines(device)), stage.position_mm[0]
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.5:  # the browser's hold messages, for 1.5 s
        presses.hold(("c", "-X"), time.monotonic())
        time.sleep(PERIOD_S)
    presses.release(("c", "-X"))
    t_release = time.monotonic()
    while 0x85 not in device.realtime and time.monotonic() - t_release < 2.0:
        time.sleep(0.001)
    cancel_ms = (time.monotonic() - t_release) * 1000
    settle(state)
    lines = jog_lines(device)[lines0:]
    moved = x0 - stage.position_mm[0]
    print(f"GRBL hold 1.5 s at 600 mm/min: {len(lines)} $J= line(s), 0x85 {cancel_ms:.0f} ms after the release, "
          f"moved {moved:.2f} mm")
    assert len(lines) == 1 and lines[0].startswith("$J=G53 G90") and lines[0].endswith("F600.0")
    assert device.realtime.count(0x85) == 1 and cancel_ms < 250  # 1-10 ms measured; more on a loaded machine
    assert steps == [] and 3.0 < moved < 10.0 * 1.5  # ~11 mm: 10 mm/s after the 0.4 s that make a hold
    assert notes == []


def test_on_grbl_a_jog_down_stops_at_the_image_limit_and_lower_until_contact_uses_the_image(grbl_studio):
    state, device, notes = grbl_studio
    stage = state.rig.stage
    lines0 = len(jog_lines(device))
    state.post_lower_until_contact(force_n=0.5, deviation_levels=6.0, feed_mm_min=120.0)
    settle(state, 30.0)
    z_contact = stage.position_mm[2]
    assert notes[-1][0] == "Contact" and -12.3 < z_contact < -12.1, (notes, z_contact)  # 6 levels at 40/mm
    descent = jog_lines(device)[lines0:]  # one slow, checked jog toward the bottom, fed in short segments
    assert len({line.rsplit("F", 1)[1] for line in descent}) == 1 and float(descent[0].rsplit("F", 1)[1]) <= 120.0
    zs = [float(line.split(" Z")[1].split(" ")[0]) for line in descent]
    assert zs == sorted(zs, reverse=True) and z_contact - 0.3 <= zs[-1] <= z_contact, (zs[-5:], z_contact)
    jog = state.post_jog(2, -1, 600.0)
    hold_until_it_stops(jog, 10.0)
    assert any("image deviation" in body for _, body, _ in notes), notes
    # 120 levels (the studio's image limit) is 3 mm into the gel; checked every 20 ms at a feed that
    # stops within a 0.25 mm sub-step (a loaded test machine may check later)
    assert -15.5 < stage.position_mm[2] < -14.8
