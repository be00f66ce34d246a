"""GrblStage under stops, alarms and lost ports (issue 14, points 2-5 and 7), against the fake GRBL 1.1 board.

Each test drives the machine into the situation the issue describes and checks what the
driver does about it: no reset on a moving machine, one unlock() for every alarm, a fault
that stays a fault with a known position, a move that ends short raising where and why.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from tactile_studio.errors import (
    DeviceNotConnectedError,
    StageAlarmError,
    StageInterruptedError,
)
from tactile_studio.rig import grbl_protocol as gp
from tactile_studio.rig.grbl import GrblStage
from tests.fakes.grbl_device import FakeGrbl
from tests.support import wait_until
from tests.test_grbl import Background, alarms, config

SLOW = {110: 1000.0, 111: 1000.0, 112: 1000.0, 120: 10.0, 121: 10.0, 122: 10.0}  # the slow machine


def moving_faster_than(device, mm_s: float):
    def check():
        with device._lock:
            m = device.motion
            return m is not None and m.s_v(time.monotonic())[1] > mm_s
    return check


def unlock_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if "unlocked" in r.getMessage() and r.levelno >= logging.WARNING]


# ---------------------------------------------------------------------- 2: a stop waits for the ramp down
def test_stop_on_a_slow_machine_waits_for_the_ramp_down_instead_of_resetting_it(tmp_path, caplog):
    with FakeGrbl(tmp_path / "tty", settings=SLOW) as dev, GrblStage(config(dev.port, feed_mm_min=1000.0)) as st:
        job = Background(st.move_by, -50.0, 0.0, 0.0)
        wait_until(moving_faster_than(dev, 8.0), 10.0, "8 mm/s", poll_s=0.005)  # ramping up at 10 mm/s^2
        t0 = time.monotonic()
        st.stop()  # from 8+ mm/s at 10 mm/s^2: 0.8 s or more of ramp down (the old fixed wait was 0.5 s)
        assert time.monotonic() - t0 >= 0.7
        error = job.join()
        assert isinstance(error, StageInterruptedError) and "stop()" in str(error)
        assert not alarms(dev) and 0x18 not in dev.realtime  # no ALARM:3: the position is kept
        assert dev.state == "Idle" and st.position_mm[0] == pytest.approx(dev.pos[0], abs=1e-3)
        assert error.position_mm[0] == pytest.approx(dev.pos[0], abs=1e-3)
        assert "no reset needed" in st.info()["locked because"]
        with caplog.at_level(logging.INFO):
            st.unlock()
        assert st.state == "idle" and not unlock_warnings(caplog)  # nothing was lost: no "position may be lost"


def test_stop_during_a_gcode_run_waits_for_hold_0_then_resets_at_rest(tmp_path):
    with FakeGrbl(tmp_path / "tty", settings=SLOW) as dev, GrblStage(config(dev.port)) as st:
        st._link.command("G1 X-40 F1000", 1.0)  # a G-code motion (not this driver's): Run, then Hold on '!'
        wait_until(moving_faster_than(dev, 5.0), 10.0, "5 mm/s", poll_s=0.005)
        seen = []

        def watch():  # the board's state until the reset
            while 0x18 not in dev.realtime:
                seen.append((dev.state, dev.substate))
                time.sleep(0.002)

        watcher = Background(watch)
        st.stop()
        watcher.join()
        assert ("Hold", 1) in seen and seen[-1] == ("Hold", 0)  # decelerated, then at rest before the reset
        assert not alarms(dev) and dev.state == "Idle" and dev.held is None  # the held motion is dropped
        assert "Hold:0" in st.info()["locked because"] and st.state == "locked"
        st.unlock()
        st.move_by(1.0, 0.0, 0.0)


def test_a_machine_that_does_not_stop_is_reset_and_the_reset_is_reported(tmp_path, caplog):
    with FakeGrbl(tmp_path / "tty", ignores_stops=True) as dev, GrblStage(config(dev.port, feed_mm_min=600.0,
                                                                                  stop_timeout_s=0.3)) as st:
        job = Background(st.move_by, -50.0, 0.0, 0.0)  # 5 s at 10 mm/s
        wait_until(lambda: dev.state == "Jog", 10.0, "the jog", poll_s=0.005)
        st.stop()
        assert isinstance(job.join(), StageInterruptedError)
        assert alarms(dev) == ["ALARM:3"] and dev.motion is None  # the last resort, and it says what it cost
        reason = st.info()["locked because"]
        assert "reset in motion" in reason and "ALARM:3" in reason
        with caplog.at_level(logging.INFO):
            st.unlock()
        assert any("position may be lost" in text for text in unlock_warnings(caplog))


def test_stop_when_the_port_is_gone_never_raises(tmp_path):
    with FakeGrbl(tmp_path / "tty") as dev, GrblStage(config(dev.port)) as st:
        dev.unplug()
        wait_until(lambda: st.state == "fault", 5.0, "the fault", poll_s=0.01)
        st.stop()
        assert st.state == "fault" and "own feed-hold or reset button" in st.info()["locked because"]


# ---------------------------------------------------------------------- 3: recovery after a lost port
def test_unlock_while_the_port_is_gone_stays_a_fault_with_a_known_position_then_recovers(tmp_path):
    with FakeGrbl(tmp_path / "tty") as dev, GrblStage(config(dev.port)) as st:
        st.move_to(-5.0, -2.0, -1.0)
        dev.unplug()
        wait_until(lambda: st.state == "fault", 5.0, "the fault", poll_s=0.01)
        for _ in range(2):  # every unlock() tries to reconnect, and says why it could not
            with pytest.raises(DeviceNotConnectedError, match="still not usable"):
                st.unlock()
            assert st.state == "fault"
            np.testing.assert_allclose(st.position_mm, [-5, -2, -1], atol=1e-3)  # last known, never NaN
        with pytest.raises(DeviceNotConnectedError):
            st.move_by(1.0, 0.0, 0.0)
        dev.replug(reset=False)  # the same board, still where it was
        st.unlock()
        assert st.state == "idle"
        np.testing.assert_allclose(st.position_mm, [-5, -2, -1], atol=1e-3)
        st.move_by(-1.0, 0.0, 0.0)
        np.testing.assert_allclose(st.position_mm, [-6, -2, -1], atol=1e-3)


# ---------------------------------------------------------------------- 4: alarms as GRBL 1.1 has them
@pytest.mark.parametrize("code", [1, 2])
def test_a_critical_alarm_is_unlocked_in_one_call_with_the_reset_it_needs(tmp_path, caplog, code):
    with FakeGrbl(tmp_path / "tty") as dev, GrblStage(config(dev.port, feed_mm_min=3000.0)) as st:
        job = Background(st.move_by, -100.0, 0.0, 0.0)
        wait_until(lambda: dev.pos[0] < -5.0, 10.0, "the move", poll_s=0.005)
        dev.trigger_alarm(code)  # a limit switch (1), or the soft limit of a G-code move (2)
        error = job.join()
        assert isinstance(error, StageInterruptedError) and f"ALARM:{code}" in str(error)
        assert st.state == "locked" and f"ALARM:{code}" in st.info()["locked because"]
        t0 = time.monotonic()
        x = st.position_mm[0]  # GRBL answers no '?' now: the last report's position, at once
        assert time.monotonic() - t0 < 0.5 and dev.pos[0] - 1e-3 <= x < 0.0  # a report during the move (a loaded host reports late)
        with caplog.at_level(logging.INFO):
            st.unlock()  # one call: reset (GRBL hears nothing else), then $X
        assert st.state == "idle" and dev.state == "Idle" and not dev.critical
        assert "$X" in dev.lines and 0x18 in dev.realtime
        assert st.position_mm[0] == pytest.approx(dev.pos[0], abs=1e-3)  # reported again after the reset
        lost = any("position may be lost" in text for text in unlock_warnings(caplog))
        assert lost == (code == 1)  # a hard limit stops the steps dead; a soft limit keeps the position
        st.move_by(1.0, 0.0, 0.0)


def test_alarm_2_from_a_gcode_move_beyond_the_travel_and_its_documented_text(tmp_path):
    assert "reset" in gp.alarm_text(2) and "retained" in gp.alarm_text(2)  # GRBL 1.1: reset, then $X
    assert gp.ALARM_CRITICAL == {1, 2}
    with FakeGrbl(tmp_path / "tty") as dev, GrblStage(config(dev.port)) as st:
        with pytest.raises(StageAlarmError, match="ALARM:2"):
            st._link.command("G1 X-500 F1000", 1.0)  # no ok comes: GRBL halts first
        assert dev.critical and st.state == "locked"
        st.unlock()
        assert st.state == "idle"


def test_a_failed_homing_resets_itself_and_unlocks_without_another_reset(tmp_path, caplog):
    with FakeGrbl(tmp_path / "tty", fail_homing=9) as dev, GrblStage(config(dev.port)) as st:
        with pytest.raises(StageAlarmError, match="ALARM:9"):
            st.home()
        assert st.state == "locked" and "no limit switch" in st.info()["locked because"]
        resets = dev.realtime.count(0x18)
        with caplog.at_level(logging.INFO):
            st.unlock()
        assert st.state == "idle" and dev.realtime.count(0x18) == resets  # GRBL reset itself already
        assert any("not homed" in text for text in unlock_warnings(caplog))


# ---------------------------------------------------------------------- 5: a move that ends short raises
def test_the_machines_feed_hold_makes_move_by_raise_where_it_stopped(tmp_path):
    with FakeGrbl(tmp_path / "tty") as dev, GrblStage(config(dev.port, feed_mm_min=3000.0)) as st:
        job = Background(st.move_by, -10.0, 0.0, 0.0)
        wait_until(lambda: dev.pos[0] < -2.0, 10.0, "the move", poll_s=0.002)
        dev.press_feed_hold()  # the button on the machine: the jog ramps down and is cancelled
        error = job.join()
        assert isinstance(error, StageInterruptedError), error
        assert "feed-hold button" in str(error) and error.target_mm == (-10.0, 0.0, 0.0)
        assert -10.0 < error.position_mm[0] < -2.0 and error.position_mm[0] == pytest.approx(dev.pos[0], abs=1e-3)
        assert f"{error.position_mm[0]:.3f}" in str(error)
        assert st.state == "locked"
        with pytest.raises(StageAlarmError):
            st.move_by(1.0, 0.0, 0.0)
        st.unlock()
        st.move_by(1.0, 0.0, 0.0)


@pytest.mark.parametrize("every_mm", [float("inf"), 0.5])
def test_the_machines_feed_hold_ends_a_continuous_jog_with_an_error_not_a_restart(tmp_path, every_mm):
    with FakeGrbl(tmp_path / "tty") as dev, GrblStage(config(dev.port)) as st:
        jog = Background(lambda: st.jog_watched(-30.0, 0.0, 0.0, feed_mm_min=1200.0, stop_when=lambda: False,
                                                every_mm=every_mm))
        wait_until(lambda: dev.pos[0] < -2.0, 10.0, "the jog", poll_s=0.002)
        dev.press_feed_hold_in_motion()  # on a loaded host, not while the machine waits for the next segment
        error = jog.join()
        assert isinstance(error, StageInterruptedError) and "feed-hold button" in str(error)
        starts = dev.jogs_started
        time.sleep(0.1)
        assert dev.jogs_started == starts and dev.state == "Idle"  # nothing went on after the hold
        assert st.state == "locked"


def test_own_jog_cancel_still_ends_a_move_early_without_an_error(tmp_path):
    with FakeGrbl(tmp_path / "tty") as dev, GrblStage(config(dev.port, feed_mm_min=3000.0)) as st:
        job = Background(st.move_by, -50.0, 0.0, 0.0)
        wait_until(lambda: dev.pos[0] < -2.0, 10.0, "the move", poll_s=0.005)
        st.cancel_jog()
        assert job.join() is None and st.state == "idle"


# ---------------------------------------------------------------------- 7: unlock warns only where it should
def test_unlock_warns_of_a_lost_position_only_after_a_reset_in_motion(tmp_path, caplog):
    with FakeGrbl(tmp_path / "tty") as dev, GrblStage(config(dev.port, feed_mm_min=3000.0)) as st:
        st.stop()  # idle: nothing lost
        with caplog.at_level(logging.INFO):
            st.unlock()
        assert not unlock_warnings(caplog)
        job = Background(st.move_by, -100.0, 0.0, 0.0)
        wait_until(lambda: dev.pos[0] < -5.0, 10.0, "the move", poll_s=0.005)
        dev.press_reset()  # the reset button mid-move: ALARM:3
        assert isinstance(job.join(), StageInterruptedError)
        caplog.clear()
        with caplog.at_level(logging.INFO):
            st.unlock()
        assert any("position may be lost" in text and "ALARM:3" in text for text in unlock_warnings(caplog))


def test_stop_time_from_the_speed_and_the_lowest_acceleration():
    # GRBL's defaults ($110=500, $120=10): 0.83 s from full speed to rest
    assert gp.stop_time_s(500.0, {110: 500.0, 120: 10.0, 121: 10.0, 122: 10.0}) == pytest.approx(500 / 60 / 10)
    # speed unknown: the fastest max rate, over the lowest acceleration
    assert gp.stop_time_s(None, {110: 1000.0, 111: 3000.0, 120: 100.0, 121: 10.0, 122: 50.0}) == pytest.approx(5.0)
