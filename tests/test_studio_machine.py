"""The machine's state as the studio shows it: the badge, the stop history, locked moves, the words."""

from __future__ import annotations

import numpy as np
import pytest

from tactile_studio.rig import Rig, open_rig
from tactile_studio.rig.grbl import GrblConfig, GrblStage
from tactile_studio.studio.machine import StopHistory, badge_html, machine_state
from tactile_studio.studio.state import StudioState
from tests.fakes import ContactSensor
from tests.fakes.grbl_device import FakeGrbl
from tests.support import wait_until

FAST = dict(boot_wait_s=0.0, connect_timeout_s=2.0, command_timeout_s=1.0, poll_interval_s=0.02,
            stop_timeout_s=1.0, motion_margin_s=2.0, feed_mm_min=6000.0)


@pytest.mark.parametrize(("kwargs", "name"), [
    (dict(stage_state="idle"), "Idle"),
    (dict(stage_state="moving", activity="jog", owner="jog"), "Jog"),
    (dict(stage_state="moving", activity="move_by", owner="jog"), "Jog"),
    (dict(stage_state="moving", activity="move_to", owner="jog"), "Run"),
    (dict(stage_state="idle", owner="collect"), "Run"),
    (dict(stage_state="lent", owner="collect"), "Run"),
    (dict(stage_state="moving", halting=True), "Hold"),
    (dict(stage_state="moving", controller="Hold"), "Hold"),
    (dict(stage_state="locked", stop_reason="STOP was pressed"), "Locked"),
    (dict(stage_state="locked", lock_reason="ALARM:1: hard limit triggered", controller="Alarm"), "Alarm"),
    (dict(stage_state="fault", fault="the GRBL port /dev/ttyUSB0 was lost; reconnect with unlock()"), "Fault"),
])
def test_the_badge_names_the_state(kwargs, name):
    state = machine_state(kwargs.pop("stage_state"), **kwargs)
    assert state.name == name
    assert state.stopped == (name in ("Alarm", "Locked", "Fault"))
    assert ("press Unlock" in state.remedy) == state.stopped
    assert "()" not in state.sentence()  # the studio's words, never the driver's API
    assert f'data-state="{name}"' in badge_html(state, [])


def test_an_alarm_reads_in_plain_words():
    state = machine_state("locked", lock_reason="ALARM:2: soft limit: a target exceeds the travel", controller="Alarm")
    assert state.sentence() == "Alarm: alarm 2: soft limit: a target exceeds the travel. Press Unlock to move again"


def test_the_history_keeps_the_last_stops_newest_first():
    history = StopHistory(length=3)
    locked = machine_state("locked", stop_reason="STOP was pressed")
    assert history.observe(locked, now_s=0.0)
    assert not history.observe(locked, now_s=1.0)  # the same stop, seen again: one entry
    history.observe(machine_state("idle"))
    for i in range(3):
        history.observe(machine_state("locked", lock_reason=f"ALARM:{i + 1}: x"))
    assert len(history.entries) == 3 and history.entries[0].endswith("Alarm: alarm 3: x")


@pytest.fixture
def sim_state(tmp_path):
    rig = open_rig("sim:ball:ideal")
    state = StudioState(rig, tmp_path)
    notes: list[tuple[str, str, str]] = []
    state.set_notify_sink(lambda title, body, level: notes.append((title, body, level)))
    yield state, notes
    state.close()


def settle(state):
    wait_until(state.motion_idle, 10.0, "the motion worker to finish")


def test_stop_locks_the_badge_and_a_locked_jog_at_the_edge_says_locked(sim_state):
    state, notes = sim_state
    state.post_move_to((14.0, 0.0, 8.5))  # at the +x edge of the travel box
    settle(state)
    assert state.machine(state.sample()).name == "Idle"
    state.emergency_stop()
    machine = state.machine(state.sample())
    assert machine.name == "Locked" and "STOP was pressed" in machine.detail and machine.remedy == "press Unlock to move again"
    assert len(state.stops.entries) == 1 and "STOP was pressed" in state.stops.entries[0]
    state.post_jog(0, 1, 600.0)
    state.post_move_by((1.0, 0.0, 0.0))
    settle(state)
    titles = [title for title, _, _ in notes]
    assert "Travel limit" not in titles
    assert notes[-1][:2] == ("Locked", notes[-1][1]) and "press Unlock to move again" in notes[-1][1]
    assert all("unlock()" not in body for _, body, _ in notes), notes  # "press Unlock", never the API
    state.post_unlock()
    settle(state)
    assert state.machine(state.sample()).name == "Idle"


def test_a_grbl_alarm_is_an_alarm_in_plain_words_and_its_remedy_is_the_button(tmp_path):
    with FakeGrbl(tmp_path / "ttyGRBL") as device, GrblStage(GrblConfig(port=device.port, **FAST)) as stage:
        state = StudioState(Rig(stage, ContactSensor(stage, contact_z_mm=-12.0, gain=40.0), spec="fake-grbl"),
                            tmp_path)
        notes: list[tuple[str, str, str]] = []
        state.set_notify_sink(lambda title, body, level: notes.append((title, body, level)))
        try:
            device.trigger_alarm(1)
            wait_until(lambda: state.machine(state.sample()).name == "Alarm", 5.0, "the alarm to show")
            machine = state.machine(state.sample())
            assert machine.detail.startswith("alarm 1: hard limit") and "press Unlock" in machine.remedy
            assert "then Unlock or Home" in machine.detail and "$X" not in machine.detail  # the buttons, not GRBL's
            assert "ALARM:" not in machine.detail and "()" not in machine.sentence()
            before = np.array(stage.position_mm)
            state.post_move_by((1.0, 0.0, 0.0))
            settle(state)
            assert notes[-1][0] == "Locked" and "press Unlock" in notes[-1][1], notes
            np.testing.assert_allclose(stage.position_mm, before, atol=1e-6)
        finally:
            state.close()


class _Handle:
    """A stand-in for a viser handle: what the jog panel sets on it."""

    disabled = False
    visible = True
    content = ""


def test_a_stop_disables_the_moving_controls_and_an_alarm_leaves_home_on():
    from types import SimpleNamespace

    from tactile_studio.studio.jog import JogPanel

    panel = JogPanel(SimpleNamespace(stops=StopHistory()))
    panel.badge, panel.stopped_note, panel.home = _Handle(), _Handle(), _Handle()
    panel.moving_controls = [_Handle(), _Handle()]
    panel.show_machine(machine_state("locked", stop_reason="STOP was pressed"))
    assert all(c.disabled for c in panel.moving_controls) and panel.home.disabled
    assert panel.stopped_note.visible and "Press Unlock to move again" in panel.stopped_note.content
    panel.show_machine(machine_state("locked", lock_reason="ALARM:1: hard limit", controller="Alarm"))
    assert all(c.disabled for c in panel.moving_controls) and not panel.home.disabled  # $H is a way out of an alarm
    panel.show_machine(machine_state("idle"))
    assert not any(c.disabled for c in panel.moving_controls) and not panel.home.disabled
    assert not panel.stopped_note.visible
