"""GrblStage against a fake GRBL 1.1 board on a pty: the driver's own pyserial code runs."""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pytest

from tactile_studio.errors import (
    ConfigError,
    DeviceNotConnectedError,
    DeviceProtocolError,
    DeviceTimeoutError,
    StageAlarmError,
    StageCommandError,
    StageInterruptedError,
    StageLimitError,
)
from tactile_studio.rig import Limits, Stage
from tactile_studio.rig import grbl_protocol as gp
from tactile_studio.rig.grbl import GrblConfig, GrblStage
from tests import rig_files
from tests.fakes.grbl_device import FakeGrbl
from tests.support import wait_until

FAST = dict(boot_wait_s=0.0, connect_timeout_s=2.0, command_timeout_s=1.0, poll_interval_s=0.02,
            stop_timeout_s=1.0, motion_margin_s=2.0, feed_mm_min=6000.0)


def config(port, **kw) -> GrblConfig:
    return GrblConfig(port=port, **{**FAST, **kw})


device = rig_files.device  # a FakeGrbl at tmp_path / "ttyGRBL" (tests/rig_files.py)


@pytest.fixture
def stage(device):
    with GrblStage(config(device.port)) as st:
        yield st


def jogs(dev) -> list[str]:
    return [line for line in dev.lines if line.startswith("$J=")]


def alarms(dev) -> list[str]:
    return [line for line in dev.sent if line.startswith("ALARM:")]


class Background:
    """Run a blocking call in a thread and keep its exception."""

    def __init__(self, fn, *args):
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(fn, *args), daemon=True)
        self.thread.start()

    def _run(self, fn, *args):
        try:
            fn(*args)
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            self.error = exc

    def join(self, timeout=5.0):
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the call did not return"
        return self.error


# ---------------------------------------------------------------------- protocol
def test_parse_status_reports():
    s = gp.parse_line("<Jog|MPos:-1.500,2.000,-0.250|FS:500,0|WCO:1.000,0.000,0.000>").status
    assert (s.state, s.mpos, s.wco, s.feed) == ("Jog", (-1.5, 2.0, -0.25), (1.0, 0.0, 0.0), 500.0)
    held = gp.parse_line("<Hold:0|WPos:0.000,0.000,0.000|FS:0,0>").status
    assert (held.state, held.substate, held.mpos, held.wpos) == ("Hold", 0, None, (0.0, 0.0, 0.0))
    for bad in ("<Idle>", "<Running|MPos:0,0,0>", "<Idle|MPos:1,2>", "<Idle,MPos:0,0,0>"):
        assert gp.parse_line(bad).kind == "unknown"


@pytest.mark.parametrize(
    "line, firmware, jogging",
    [
        ("Grbl 1.1h ['$' for help]", "Grbl", True),
        ("GrblHAL 1.1f ['$' or '$HELP' for help]", "GrblHAL", True),
        ("Grbl 3.7 [FluidNC v3.7.8 (wifi) '$' for help]", "Grbl", True),
        ("Grbl 0.9j ['$' for help]", "Grbl", False),
    ],
)
def test_banners(line, firmware, jogging):
    msg = gp.parse_line(line)
    assert msg.kind == "banner" and msg.banner.firmware == firmware and msg.banner.supports_jogging is jogging


def test_message_kinds_and_code_texts():
    kinds = {t: gp.parse_line(t).kind for t in ("ok", "error:15", "ALARM:3", "$130=200.000", "$N0=G54",
                                               "[MSG:Caution: Unlocked]", "[GC:G0 G54]", ">G54:ok", "\x7f#garbage")}
    assert list(kinds.values()) == ["ok", "error", "alarm", "setting", "feedback", "msg", "feedback", "startup",
                                    "unknown"]
    assert "travel" in gp.error_text(15) and "reset while in motion" in gp.alarm_text(3)
    assert "unknown" in gp.error_text(99)


def test_jog_command_format():
    assert gp.jog_command([1.0, 0.0, -0.25], feed_mm_min=1000, relative=True) == "$J=G91 G21 X1.000 Z-0.250 F1000.0"
    assert gp.jog_command([-10, -0.0001, 0], feed_mm_min=600, relative=False) == (
        "$J=G53 G90 G21 X-10.000 Y0.000 Z0.000 F600.0"
    )


def test_step_time_and_paper_rate_warning():
    # 6 mm at a 100 mm/s cruise with 2000 mm/s^2 ramps (5 mm of them): 6/100 + 100/2000 s
    assert gp.step_time_s(6.0, feed_mm_min=6000, max_rate_mm_min=9000, accel_mm_s2=2000) == pytest.approx(0.11)
    # never reaching cruise: triangle profile, t = 2 sqrt(d / a)
    assert gp.step_time_s(6.0, feed_mm_min=60000, max_rate_mm_min=60000, accel_mm_s2=10) == pytest.approx(
        2 * math.sqrt(0.6)
    )
    slow = {110: 500.0, 111: 6000.0, 112: 6000.0, 120: 10.0, 121: 1000.0, 122: 1000.0}
    warnings = gp.rate_warnings(slow, feed_mm_min=6000)
    assert len(warnings) == 1 and warnings[0].startswith("X:") and "$110=500" in warnings[0]


# ---------------------------------------------------------------------- connect
def test_connect_reads_settings_and_moves_nothing(device, stage):
    assert isinstance(stage, Stage)
    assert stage.state == "idle"
    assert stage.limits == Limits((-200.0, 0.0), (-200.0, 0.0), (-50.0, 0.0))  # GRBL's [-$13x, 0]
    np.testing.assert_allclose(stage.position_mm, [0, 0, 0])
    # a board that keeps running when the port opens: '?' answered at once, no reset, no banner wait
    assert device.lines == ["$I", "$$"] and set(device.realtime) == {ord("?")}
    assert "Grbl 1.1h" in stage.info()["firmware"] and "no reset" in stage.info()["connect"]


def test_slow_machine_warns(tmp_path, caplog):
    with FakeGrbl(tmp_path / "tty", settings={120: 10.0}) as dev, caplog.at_level(logging.WARNING):
        GrblStage(config(dev.port)).close()
    assert any("6 mm step" in r.message and "$120=10" in r.message for r in caplog.records)


def test_configured_start_outside_machine_box_is_refused(device):
    with pytest.raises(ConfigError, match="start_mm"):
        GrblStage(config(device.port, start_mm=(10.0, 0.0, 0.0)))
    assert jogs(device) == []


# ---------------------------------------------------------------------- moves
def test_relative_move_goes_idle_jog_idle_with_real_timing(device, stage):
    seen = []
    t0 = time.monotonic()
    job = Background(stage.move_by, -20.0, 0.0, 0.0)
    while job.thread.is_alive():
        seen.append(device.state)
        time.sleep(0.005)
    assert job.join() is None
    elapsed = time.monotonic() - t0
    # 20 mm at 100 mm/s with 2000 mm/s^2 ramps: 0.2 s + 0.05 s
    assert elapsed >= 0.25
    assert "Jog" in seen and device.state == "Idle"
    np.testing.assert_allclose(stage.position_mm, [-20, 0, 0], atol=1e-3)
    assert jogs(device) == ["$J=G91 G21 X-20.000 F6000.0"]


def test_absolute_move_in_machine_coordinates(device, stage):
    stage.move_to(-5.0, -7.5, -1.25)
    np.testing.assert_allclose(stage.position_mm, [-5, -7.5, -1.25], atol=1e-3)
    assert jogs(device) == ["$J=G53 G90 G21 X-5.000 Y-7.500 Z-1.250 F6000.0"]


def test_work_position_reports_are_converted_with_wco(tmp_path):
    with FakeGrbl(tmp_path / "tty", settings={10: 0}, wco=(10.0, 20.0, 5.0)) as dev:
        with GrblStage(config(dev.port)) as st:
            st.move_to(-5.0, -5.0, -1.0)
            for _ in range(12):  # WCO appears only every tenth report
                np.testing.assert_allclose(st.position_mm, [-5, -5, -1], atol=1e-3)
                time.sleep(0.03)


@pytest.mark.parametrize("move", [(1.0, 0.0, 0.0), (0.0, -500.0, 0.0), (math.nan, 0, 0), (0, math.inf, 0)])
def test_client_limits_refuse_before_anything_is_sent(device, stage, move):
    with pytest.raises(StageLimitError, match="nothing moved|finite"):
        stage.move_by(*move)
    with pytest.raises(StageLimitError):
        stage.move_to(*move)  # as absolute targets these are outside the box too
    assert jogs(device) == [] and stage.state == "idle"


def test_machine_soft_limit_error_15(device):
    shifted = Limits((-250.0, -50.0), (-200.0, 0.0), (-50.0, 0.0))  # $130=200 wide, but off the machine's [-200, 0]
    with GrblStage(config(device.port, limits=shifted)) as st:
        with pytest.raises(StageLimitError, match="error:15"):
            st.move_to(-250.0, 0.0, 0.0)
        assert st.state == "idle"
        np.testing.assert_allclose(st.position_mm, [0, 0, 0])
    assert device.jogs_started == 0


def test_limits_wider_than_the_machine_travel_are_refused_at_connect(device):
    wide = Limits((-300.0, 0.0), (-200.0, 0.0), (-50.0, 0.0))  # x wider than the machine's $130=200
    with pytest.raises(ConfigError, match=r"x_mm \[-300, 0\] spans 300 mm.*\$130=200 mm"):
        GrblStage(config(device.port, limits=wide))
    assert jogs(device) == []
    with FakeGrbl(device.link_path + "2", settings={132: 20.0}) as small:  # a short z axis
        with pytest.raises(ConfigError, match=r"z_mm .* spans 50 mm.*\$132=20 mm"):
            GrblStage(config(small.port, limits=Limits((-200.0, 0.0), (-200.0, 0.0), (-50.0, 0.0))))
        with GrblStage(config(small.port, limits=Limits((-200.0, 0.0), (-200.0, 0.0), (-20.0, 0.0)))) as st:
            assert st.limits.z_mm == (-20.0, 0.0)  # exactly the travel is fine


# ---------------------------------------------------------------------- stop, alarms, unlock, home
def test_stop_during_a_move_holds_and_locks_without_a_reset(device):
    with GrblStage(config(device.port, feed_mm_min=3000.0)) as st:
        job = Background(st.move_by, -150.0, 0.0, 0.0)  # 3 s at 50 mm/s
        wait_until(lambda: device.pos[0] < -5.0, 10.0, "the move", poll_s=0.005)
        st.stop()
        error = job.join()
        assert isinstance(error, StageInterruptedError) and "stop()" in str(error)
        assert st.state == "locked"
        # the feed hold cancels a jog: GRBL ramps down and is Idle, so no reset (and no ALARM:3)
        assert ord("!") in device.realtime and 0x18 not in device.realtime and not alarms(device)
        x = st.position_mm[0]
        assert -150.0 < x < -5.0 and x == pytest.approx(device.pos[0], abs=1e-3)  # stopped part way, known
        assert error.position_mm[0] == pytest.approx(x, abs=1e-3) and error.target_mm == (-150.0, 0.0, 0.0)
        with pytest.raises(StageAlarmError, match="unlock"):
            st.move_by(0.0, 0.0, -1.0)
        assert len(jogs(device)) == 1
        st.unlock()
        assert st.state == "idle"
        st.move_by(1.0, 0.0, 0.0)
        assert st.position_mm[0] == pytest.approx(x + 1.0, abs=1e-3)


def test_stop_when_idle_never_raises_and_locks(stage, device):
    stage.stop()
    assert stage.state == "locked" and device.state == "Idle"
    stage.stop()  # twice is fine
    stage.unlock()
    assert stage.state == "idle"


def test_reset_during_motion_gives_alarm_3(device):
    with GrblStage(config(device.port, feed_mm_min=3000.0)) as st:
        job = Background(st.move_by, -100.0, 0.0, 0.0)
        time.sleep(0.2)
        with device._lock:  # the board's reset button, pressed mid-move
            device._reset(time.monotonic())
        error = job.join()
        assert isinstance(error, StageAlarmError) and "ALARM:3" in str(error)
        assert st.state == "locked" and "reset while in motion" in st.info()["locked because"]
        with pytest.raises(StageAlarmError):
            st.move_by(1.0, 0.0, 0.0)
        st.unlock()  # $X
        assert "$X" in device.lines and device.state == "Idle" and st.state == "idle"


def test_start_in_alarm_then_home(tmp_path):
    with FakeGrbl(tmp_path / "tty", start_in_alarm=True) as dev, GrblStage(config(dev.port)) as st:
        assert st.state == "locked"
        with pytest.raises(StageAlarmError):
            st.move_by(-1.0, 0.0, 0.0)
        st.home()
        assert st.state == "idle"
        np.testing.assert_allclose(st.position_mm, [-1, -1, -1])  # pulled off the switches by $27
        assert jogs(dev) == []


def test_home_refused_when_disabled(tmp_path):
    with FakeGrbl(tmp_path / "tty", settings={22: 0}) as dev, GrblStage(config(dev.port)) as st:
        with pytest.raises(StageCommandError, match=r"\$22=0"):
            st.home()
        assert "$H" not in dev.lines


def test_jog_cancel_ends_a_move_early(device, stage):
    job = Background(stage.move_by, -100.0, 0.0, 0.0)
    time.sleep(0.15)
    stage.cancel_jog()
    assert job.join() is None
    assert -100.0 < stage.position_mm[0] < -1.0 and 0x85 in device.realtime
    assert stage.state == "idle"


def test_gcode_during_jog_is_locked_out(device, stage):
    stage.jog(-50.0, 0.0, 0.0)
    with pytest.raises(StageAlarmError, match="error:9"):
        stage._link.command("G4 P0", 1.0)  # why moves poll '?' instead of a dwell
    stage.cancel_jog()


# ---------------------------------------------------------------------- lost port, bad devices
def test_port_vanishing_faults_then_reconnects(device):
    with GrblStage(config(device.port, feed_mm_min=3000.0)) as st:
        job = Background(st.move_by, -100.0, 0.0, 0.0)
        time.sleep(0.2)
        device.unplug()
        assert isinstance(job.join(), DeviceNotConnectedError)
        assert st.state == "fault"
        st.stop()  # must not raise
        with pytest.raises(DeviceNotConnectedError):
            st.move_by(1.0, 0.0, 0.0)
        device.replug()
        st.unlock()  # reconnects, then $X
        assert st.state == "idle"
        st.move_by(-2.0, 0.0, 0.0)
        np.testing.assert_allclose(st.position_mm, [-2, 0, 0], atol=1e-3)


def test_nonexistent_port(tmp_path):
    with pytest.raises(DeviceNotConnectedError, match="could not open"):
        GrblStage(config(str(tmp_path / "ttyNOPE")))


def test_refused_network_port():
    with pytest.raises(DeviceNotConnectedError, match="could not open"):
        GrblStage(config("socket://127.0.0.1:9"))


def test_device_answering_garbage(tmp_path):
    with FakeGrbl(tmp_path / "tty", garbage=True) as dev:
        with pytest.raises(DeviceProtocolError, match="not as GRBL"):
            GrblStage(config(dev.port, connect_timeout_s=0.5))
        assert jogs(dev) == []


def test_silent_device(tmp_path):
    with FakeGrbl(tmp_path / "tty", silent=True) as dev:
        with pytest.raises(DeviceTimeoutError, match="no answer"):
            GrblStage(config(dev.port, connect_timeout_s=0.3))


def test_old_grbl_is_refused(tmp_path):
    with FakeGrbl(tmp_path / "tty", version="0.9j") as dev:
        with pytest.raises(DeviceProtocolError, match="1.1"):
            GrblStage(config(dev.port))


@pytest.mark.parametrize("bad", [dict(port=""), dict(baud=0), dict(feed_mm_min=-1.0), dict(poll_interval_s=math.nan),
                                 dict(start_mm=(0, 0)), dict(boot_wait_s=-1)])
def test_config_validation_names_the_field(bad):
    name = next(iter(bad))
    with pytest.raises(ConfigError, match=name):
        GrblConfig(**{"port": "/dev/ttyUSB0", **bad})
