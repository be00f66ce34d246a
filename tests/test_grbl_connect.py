"""Connecting to GRBL (issue 14, points 1, 6 and 7): an exclusive port, no needless reset, lost
reports asked again, honest lock reasons and status; and the ``stage`` command around them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tactile_studio.errors import DevicePortBusyError, DeviceTimeoutError
from tactile_studio.rig.grbl import GrblStage
from tests.fakes.grbl_device import FakeGrbl
from tests.support import wait_until
from tests.test_grbl import Background, alarms, config
from tests.test_stage_cli import run as run_cli

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def device(tmp_path):
    with FakeGrbl(tmp_path / "ttyGRBL") as dev:
        yield dev


def rig_toml(tmp_path, device, *, feed_mm_min=6000.0) -> str:
    path = tmp_path / "rig.toml"
    path.write_text(f'[stage]\nkind = "grbl"\nport = "{device.port}"\nfeed_mm_min = {feed_mm_min}\n'
                    'poll_interval_s = 0.02\n[sensor]\nkind = "camera"\ndevice = 97\n'
                    '[guard]\nenabled = false\n')  # the stage alone: no camera here for the contact guard
    return str(path)


# ---------------------------------------------------------------------- 1: one program per machine
def test_a_second_open_of_the_port_is_refused_and_says_how_to_stop_the_machine(device):
    with GrblStage(config(device.port, feed_mm_min=3000.0)) as first:
        lines, realtime = list(device.lines), list(device.realtime)
        with pytest.raises(DevicePortBusyError) as caught:
            GrblStage(config(device.port))
        text = str(caught.value)
        assert device.port in text and f"pid {os.getpid()}" in text and "this process" in text
        assert "STOP" in text and "Ctrl-C" in text and "machine's own feed-hold or reset button" in text
        assert device.lines == lines and device.realtime == realtime  # the second one sent nothing
        first.move_by(-2.0, 0.0, 0.0)  # and the first still drives the machine
        np.testing.assert_allclose(first.position_mm, [-2, 0, 0], atol=1e-3)
    with GrblStage(config(device.port)) as again:  # closing released the port
        assert again.state == "idle"


def test_stage_stop_while_another_program_jogs_gets_the_busy_error_and_disturbs_nothing(tmp_path, device, capsys):
    with GrblStage(config(device.port, feed_mm_min=3000.0)) as owner:
        job = Background(owner.move_by, -20.0, 0.0, 0.0)
        wait_until(lambda: device.state == "Jog", 10.0, "the jog", poll_s=0.005)
        assert run_cli(["stage", "--rig", rig_toml(tmp_path, device), "stop"]) == 2
        out = capsys.readouterr().out
        assert "in use by" in out and "press STOP in that program" in out
        assert job.join() is None  # the jog arrived: no reset split its bytes, no ALARM:3
        assert not alarms(device) and 0x18 not in device.realtime
        np.testing.assert_allclose(owner.position_mm, [-20, 0, 0], atol=1e-3)


def test_a_second_process_is_refused_with_the_holders_pid(tmp_path, device):
    toml = rig_toml(tmp_path, device)
    script = ("import sys; from tests.test_stage_cli import run; sys.exit(run(sys.argv[1:]))")
    with GrblStage(config(device.port)):
        done = subprocess.run([sys.executable, "-c", script, "stage", "--rig", toml, "status"], cwd=REPO,
                              capture_output=True, text=True, timeout=120, env={**os.environ, "MUJOCO_GL": "disable"})
    assert done.returncode == 2, done.stderr
    assert f"in use by pid {os.getpid()}" in done.stdout and "kill -INT" in done.stdout


HOLD_THE_PORT = """
import sys, time
from tactile_studio.rig.grbl import GrblConfig, GrblStage
with GrblStage(GrblConfig(port=sys.argv[1], boot_wait_s=0.0, connect_timeout_s=5.0)):
    print("holding", flush=True)
    time.sleep(60)
"""


def test_the_busy_message_names_only_the_locks_holder_not_every_process_with_the_port_open(tmp_path, device):
    holder = subprocess.Popen([sys.executable, "-c", HOLD_THE_PORT, device.port], cwd=REPO, stdout=subprocess.PIPE,
                              text=True, env={**os.environ, "MUJOCO_GL": "disable"})
    try:
        assert holder.stdout.readline().strip() == "holding"
        onlooker = os.open(device.port, os.O_RDWR | os.O_NOCTTY)  # open, as a terminal would, without the lock
        try:
            with pytest.raises(DevicePortBusyError) as caught:
                GrblStage(config(device.port))
        finally:
            os.close(onlooker)
        text = str(caught.value)
        assert f"in use by pid {holder.pid} (" in text and f"kill -INT {holder.pid})" in text, text
        assert f"pid {os.getpid()}" not in text and "this process" not in text, text  # the onlooker holds no lock
    finally:
        holder.kill()
        holder.wait()


def test_ctrl_c_during_a_cli_jog_stops_the_machine_and_keeps_the_position(tmp_path, device, capsys):
    toml = rig_toml(tmp_path, device, feed_mm_min=1200.0)  # 20 mm/s: 150 mm take 7.5 s

    def interrupt():
        wait_until(lambda: device.pos[0] < -2.0, 30.0, "the jog", poll_s=0.005)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=interrupt, daemon=True).start()
    assert run_cli(["stage", "--rig", toml, "jog", "-150", "0", "0"]) == 130
    out = capsys.readouterr()
    assert "stopped by Ctrl-C at (" in out.out + out.err
    assert ord("!") in device.realtime and not alarms(device) and device.state == "Idle"
    assert -150.0 < device.pos[0] < -2.0


def test_stage_stop_halts_a_jog_left_running_by_a_program_that_died(tmp_path, device, capsys):
    with device._lock:
        device._line("$J=G91 G21 X-100.000 F600.0")  # 10 s of jog, and its program is gone
    wait_until(lambda: device.pos[0] < -1.0, 10.0, "the orphan jog", poll_s=0.005)
    assert run_cli(["stage", "--rig", rig_toml(tmp_path, device), "stop"]) == 0
    assert "stopped; state locked" in capsys.readouterr().out
    assert device.state == "Idle" and ord("!") in device.realtime and not alarms(device)
    assert -100.0 < device.pos[0] < -1.0
    with GrblStage(config(device.port)) as st:  # and a connect that finds one halts it too
        assert st.state == "idle"
    with device._lock:
        device._line("$J=G91 G21 X-50.000 F600.0")
    with GrblStage(config(device.port)) as st:
        assert st.state == "locked" and "was moving (Jog) when this connection opened" in st.info()["locked because"]
        assert device.state == "Idle"


# ---------------------------------------------------------------------- 6: connect fast
def test_connecting_to_a_board_that_does_not_reboot_takes_no_banner_wait_and_no_reset(device):
    t0 = time.monotonic()
    with GrblStage(config(device.port, boot_wait_s=2.0)) as st:  # the default boot wait
        elapsed = time.monotonic() - t0
        assert st.state == "idle" and "no reset" in st.info()["connect"]
    assert elapsed < 1.0, elapsed  # was boot_wait_s (2 s), then a soft reset
    assert 0x18 not in device.realtime and device.lines == ["$I", "$$"]


def test_a_board_that_reboots_on_open_is_waited_for_not_reset(tmp_path):
    with FakeGrbl(tmp_path / "tty", reboot_on_open=True, boot_time_s=0.4) as dev:
        t0 = time.monotonic()
        with GrblStage(config(dev.port, boot_wait_s=2.0)) as st:
            assert time.monotonic() - t0 >= 0.4 and st.state == "idle"
            assert "rebooted on open" in st.info()["connect"] and "Grbl 1.1h" in st.info()["firmware"]
        assert 0x18 not in dev.realtime and "$I" not in dev.lines  # the banner named the firmware


def test_a_quiet_board_is_reset_after_the_boot_wait(tmp_path):
    with FakeGrbl(tmp_path / "tty") as dev:
        dev.trigger_alarm(1)  # halted in a critical alarm before we came: it answers nothing
        with GrblStage(config(dev.port, boot_wait_s=0.3)) as st:
            assert 0x18 in dev.realtime and "soft reset" in st.info()["connect"]
            assert st.state == "locked" and "already in alarm" in st.info()["locked because"]
            st.unlock()
            assert st.state == "idle"


# ---------------------------------------------------------------------- 7: the smaller points
def test_a_lost_status_report_is_asked_again(device):
    with GrblStage(config(device.port, feed_mm_min=3000.0, command_timeout_s=1.0)) as st:
        job = Background(st.move_by, -20.0, 0.0, 0.0)
        wait_until(lambda: device.state == "Jog", 10.0, "the jog", poll_s=0.005)
        device.drop_reports = 2  # two '?' in a row lost (more than one re-ask)
        assert job.join() is None and device.drop_reports == 0
        np.testing.assert_allclose(st.position_mm, [-20, 0, 0], atol=1e-3)
        device.drop_reports = 100  # a board that stopped answering still times out
        with pytest.raises(DeviceTimeoutError, match="asked"):
            st._link.query_status(0.6)


def test_the_lock_reason_after_an_earlier_alarm_is_not_called_a_homing_lock(tmp_path, device):
    with GrblStage(config(device.port, feed_mm_min=3000.0)) as st:
        job = Background(st.move_by, -100.0, 0.0, 0.0)
        wait_until(lambda: device.pos[0] < -5.0, 10.0, "the move", poll_s=0.005)
        device.press_reset()  # ALARM:3; then this program ends without unlocking
        job.join()
    with GrblStage(config(device.port)) as later:
        reason = later.info()["locked because"]
        assert later.state == "locked" and "homing lock" not in reason and "already in alarm" in reason
    with FakeGrbl(tmp_path / "tty2", reboot_on_open=True, boot_time_s=0.1, start_in_alarm=True) as booting:
        with GrblStage(config(booting.port, boot_wait_s=2.0)) as fresh:  # a real power-up with $22=1
            assert "homing lock" in fresh.info()["locked because"]


def test_status_flags_a_position_outside_the_travel_box(tmp_path, device, capsys):
    device.pos = [5.0, -10.0, 0.0]  # x beyond the machine's [-200, 0]: not homed, or wrong limits
    with GrblStage(config(device.port)) as st:
        assert "OUTSIDE the travel limits: x 5.000 not in [-200, 0]" in st.info()["position check"]
    assert run_cli(["stage", "--rig", rig_toml(tmp_path, device), "status"]) == 0
    assert "WARNING: OUTSIDE the travel limits" in capsys.readouterr().out


def test_state_reads_moving_right_after_a_non_blocking_jog(device):
    with GrblStage(config(device.port, feed_mm_min=600.0)) as st:
        st.jog(-20.0, 0.0, 0.0)
        assert st.state == "moving"
        st.cancel_jog()
        wait_until(lambda: st.state == "idle", 10.0, "idle after the cancel", poll_s=0.01)
