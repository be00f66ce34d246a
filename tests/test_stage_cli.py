"""``tactile-studio stage``: on a GRBL rig.toml (fake board) and on sim:*."""

from __future__ import annotations

import argparse

import pytest

from tactile_studio.cli import error_message
from tactile_studio.commands import stage as stage_cmd
from tactile_studio.errors import TactileStudioError
from tests.fakes import make_video
from tests.fakes.grbl_device import FakeGrbl

FAST_STAGE = 'boot_wait_s = 0.0\npoll_interval_s = 0.02\nfeed_mm_min = 6000.0\nconnect_timeout_s = 2.0\n'


def run(argv: list[str]) -> int:
    """The stage command as cli.main runs it (same error handling), without the other commands."""
    parser = argparse.ArgumentParser(prog="tactile-studio")
    stage_cmd.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except TactileStudioError as exc:
        print(error_message(exc, args))
        return 2


@pytest.fixture
def device(tmp_path):
    with FakeGrbl(tmp_path / "ttyGRBL") as dev:
        yield dev


@pytest.fixture
def rig_toml(tmp_path, device):
    """A GRBL rig whose camera is a video file; ``broken`` has a camera that does not open."""
    video = make_video(tmp_path / "gel.avi")
    stage = f'[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
    good, broken = tmp_path / "rig.toml", tmp_path / "broken.toml"
    good.write_text(stage + f'[sensor]\nkind = "camera"\ndevice = "{video}"\n[guard]\nmax_deviation = 250.0\n')
    broken.write_text(stage + '[sensor]\nkind = "camera"\ndevice = 97\n')
    return str(good), str(broken)


def test_status_needs_no_camera(rig_toml, device, capsys):
    _, broken = rig_toml
    assert run(["stage", "--rig", broken, "status"]) == 0
    out = capsys.readouterr().out
    assert "state:    idle" in out and "position: (0.000, 0.000, 0.000) mm" in out
    assert "Grbl 1.1h" in out and "max travel ($130-$132, mm): 200, 200, 50" in out


def test_jog_home_stop_unlock(rig_toml, device, capsys):
    good, broken = rig_toml
    assert run(["stage", "--rig", good, "jog", "-2", "-1", "-0.5"]) == 0
    assert "at (-2.000, -1.000, -0.500) mm" in capsys.readouterr().out
    assert run(["stage", "--rig", broken, "home"]) == 0
    assert "homed; at (-1.000, -1.000, -1.000) mm" in capsys.readouterr().out
    lines = len(device.lines)
    assert run(["stage", "--rig", broken, "stop"]) == 0  # an idle machine: nothing to stop
    assert "nothing to stop: the machine is idle and was sent nothing" in capsys.readouterr().out
    assert ord("!") not in device.realtime and 0x18 not in device.realtime  # no feed hold, no reset
    assert set(device.lines[lines:]) <= {"$$", "$I", "$G"}  # nothing but the handshake's questions
    assert run(["stage", "--rig", broken, "status"]) == 0
    assert "state:    idle" in capsys.readouterr().out and device.state == "Idle"
    assert run(["stage", "--rig", broken, "unlock"]) == 0
    assert "unlocked; state idle" in capsys.readouterr().out


def test_a_locked_stage_names_the_command_that_unlocks_it(rig_toml, device, capsys):
    _, broken = rig_toml
    device.trigger_alarm(1)
    assert run(["stage", "--rig", broken, "status"]) == 0
    out = capsys.readouterr().out
    assert "state:    locked" in out and f"run `tactile-studio stage --rig {broken} unlock`" in out
    assert "unlock()" not in out and "home()" not in out
    with open(broken, "a") as f:
        f.write("[guard]\nenabled = false\n")
    assert run(["stage", "--rig", broken, "jog", "-1", "0", "0"]) == 2
    out = capsys.readouterr().out
    assert f"run `tactile-studio stage --rig {broken} unlock`" in out and "unlock()" not in out, out
    assert device.jogs_started == 0


def test_jog_outside_the_limits_is_an_error_and_nothing_moves(rig_toml, device, capsys):
    good, _ = rig_toml
    assert run(["stage", "--rig", good, "jog", "5", "0", "0"]) == 2
    assert "outside the travel limits" in capsys.readouterr().out
    assert device.jogs_started == 0


def test_guarded_jog_needs_the_camera(rig_toml, device, capsys):
    _, broken = rig_toml
    text = open(broken).read()
    assert run(["stage", "--rig", broken, "jog", "-1", "0", "0"]) == 2  # no [guard] table: the guard is on
    assert "did not open" in capsys.readouterr().out and device.jogs_started == 0
    with open(broken, "w") as f:
        f.write(text + "[guard]\nmax_deviation = 40.0\n")
    assert run(["stage", "--rig", broken, "jog", "-1", "0", "0"]) == 2
    with open(broken, "w") as f:
        f.write(text + "[guard]\nenabled = false\n")
    assert run(["stage", "--rig", broken, "jog", "-1", "0", "0"]) == 0  # the guard off: the stage alone
    assert device.jogs_started == 1


def test_bad_rig_specs(tmp_path, capsys):
    assert run(["stage", "--rig", "gantry", "status"]) == 2
    assert "path/to/rig.toml" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text('[stage]\nkind = "grbl"\nport = "/dev/x"\nfeed_mm_min = "fast"\n[sensor]\nkind = "camera"\n')
    assert run(["stage", "--rig", str(bad), "status"]) == 2
    assert "stage.feed_mm_min" in capsys.readouterr().out


def test_sim_rig(capsys):
    from tactile_studio.rig import open_rig

    try:
        open_rig("sim:ball").close()
    except Exception as exc:  # the simulator is being written alongside this work
        pytest.skip(f"sim:ball does not open yet: {exc}")
    assert run(["stage", "--rig", "sim:ball", "status"]) == 0
    assert "state:" in capsys.readouterr().out
    assert run(["stage", "--rig", "sim:ball", "jog", "0", "0", "0.5"]) == 0
    assert "at (" in capsys.readouterr().out


def test_registered_in_the_cli(rig_toml, capsys):
    cli = pytest.importorskip("tactile_studio.cli")
    assert "stage" in cli.COMMANDS
    try:
        parser = cli.build_parser()
    except ImportError as exc:  # another command is mid-edit
        pytest.skip(f"cli does not build yet: {exc}")
    _, broken = rig_toml
    args = parser.parse_args(["stage", "--rig", broken, "status"])
    assert args.func is stage_cmd.run
    assert cli.main(["stage", "--rig", "gantry", "status"]) == 2
