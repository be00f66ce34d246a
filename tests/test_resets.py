"""The reset between episodes: rig.toml's [reset], reset_for's hooks, and collection using them."""

from __future__ import annotations

import os
import select
import threading
import time
import tty

import numpy as np
import pytest

from tactile_studio.data import collect as collect_module
from tactile_studio.data.collect import CollectConfig, collect
from tactile_studio.data.episodes import episode_indices
from tactile_studio.data.resets import SerialLineReset, WaitReset, reset_for
from tactile_studio.errors import ConfigError, DeviceNotConnectedError
from tactile_studio.rig import open_rig
from tactile_studio.rig.base import Limits, Rig
from tactile_studio.rig.config import ResetConfig, load_rig_config
from tests import rig_files
from tests.fakes import ContactSensor, FakeStage, make_video
from tests.rig_files import FAST_STAGE, write

device = rig_files.device  # the fixtures rig.toml tests share (tests/rig_files.py)
fake_sim = rig_files.fake_sim
HEAD = '[stage]\nkind = "grbl"\nport = "/dev/ttyGRBL"\n[sensor]\nkind = "camera"\n'


def bench_rig(reset_config, task="die") -> Rig:
    """A hardware (not simulated) rig of in-memory parts: the stage starts pressed at z = -3."""
    stage = FakeStage(Limits((-50.0, 50.0), (-50.0, 50.0), (-20.0, 10.0)), start=(1.0, 2.0, -3.0))
    return Rig(stage, ContactSensor(stage), spec="rig.toml", task=task, start_mm=(0.0, 0.0, 5.0),
               reset_config=reset_config)


class FakeResetter:
    """A resetter on a pseudo-terminal: records each line it gets and answers ``answer`` (or nothing)."""

    def __init__(self, answer: bytes | None = b"ok\r\n"):
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self.answer, self.lines = answer, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self):
        buf = b""
        while not self._stop.is_set():
            if not select.select([self.master], [], [], 0.02)[0]:
                continue
            try:
                buf += os.read(self.master, 1024)
            except OSError:
                continue
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                self.lines.append(line.decode().strip())
                if self.answer is not None:
                    os.write(self.master, self.answer)

    def close(self):
        self._stop.set()
        self._thread.join(timeout=2)
        os.close(self.master)
        os.close(self._slave)


# ---------------------------------------------------------------------- rig.toml
def test_each_kind_parses(tmp_path):
    assert load_rig_config(write(tmp_path, HEAD)).reset is None
    wait = load_rig_config(write(tmp_path, HEAD + '[reset]\nkind = "wait"\nseconds = 0.5\n')).reset
    assert wait == ResetConfig(kind="wait", seconds=0.5)
    assert load_rig_config(write(tmp_path, HEAD + '[reset]\nseconds = 4\n')).reset == ResetConfig(seconds=4.0)
    serial = load_rig_config(write(tmp_path, HEAD + '[reset]\nkind = "serial"\nport = "/dev/ttyUSB1"\n'
                                                    'line = "GO"\nbaud = 9600\nwait_s = 1.5\n')).reset
    assert serial == ResetConfig(kind="serial", port="/dev/ttyUSB1", line="GO", baud=9600, wait_s=1.5)
    assert load_rig_config(write(tmp_path, HEAD + '[reset]\nkind = "serial"\nport = "loop://"\n')).reset.line == "RESET"
    assert load_rig_config(write(tmp_path, HEAD + '[reset]\nkind = "prompt"\n')).reset.kind == "prompt"


@pytest.mark.parametrize(
    "table, message",
    [
        ('kind = "robot"', "reset.kind must be one of 'wait', 'serial', 'prompt', got 'robot'"),
        ('kind = "serial"', "reset.port is required for a 'serial' reset: give the resetter's own serial port"),
        ('kind = "serial"\nport = "/dev/ttyGRBL"', "reset.port '/dev/ttyGRBL' is the stage's port"),
        ('seconds = -1.0', "ResetConfig.seconds must be a number from 0 to 3600"),
        ('seconds = nan', "reset.seconds must be a finite number, got nan"),
        ('seconds = "2"', "reset.seconds must be a finite number, got '2' (string)"),
        ('kind = "serial"\nport = "loop://"\nwait_s = -0.5', "ResetConfig.wait_s must be a number from 0 to 3600"),
        ('kind = "serial"\nport = "loop://"\nbaud = 0', "ResetConfig.baud must be a positive integer"),
        ('second = 2.0', "unknown key reset.second (did you mean 'seconds'?); valid keys for [reset]: kind, seconds"),
        ('kind = "wait"\nport = "/dev/ttyUSB1"', "reset.port is for kind = 'serial', not 'wait'; a 'wait' reset "
                                                 "takes kind, seconds"),
        ('kind = "prompt"\nseconds = 1.0', "a 'prompt' reset takes kind"),
    ],
)
def test_bad_reset_tables_say_what_is_wrong(tmp_path, table, message):
    path = write(tmp_path, HEAD + "[reset]\n" + table + "\n")
    with pytest.raises(ConfigError) as info:
        load_rig_config(path)
    assert message in str(info.value) and path in str(info.value)


def test_the_stage_port_is_refused_through_a_symlink(tmp_path):
    (tmp_path / "ttyUSB0").touch()
    os.symlink(tmp_path / "ttyUSB0", tmp_path / "by-id-grbl")
    text = (f'[stage]\nkind = "grbl"\nport = "{tmp_path}/ttyUSB0"\n[sensor]\nkind = "camera"\n'
            f'[reset]\nkind = "serial"\nport = "{tmp_path}/by-id-grbl"\n')
    with pytest.raises(ConfigError, match="is the stage's port"):
        load_rig_config(write(tmp_path, text))


def test_reset_config_checks_itself():
    with pytest.raises(ConfigError, match="ResetConfig.port is required for a 'serial' reset"):
        ResetConfig(kind="serial")
    with pytest.raises(ConfigError, match="ResetConfig.line must be one non-empty line"):
        ResetConfig(kind="serial", port="loop://", line="A\nB")


def test_the_opened_rig_carries_its_reset(tmp_path, device, fake_sim):
    head = f'task = "ball"\n[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
    with open_rig(write(tmp_path, head + '[sensor]\nkind = "sim"\n[reset]\nseconds = 0.5\n')) as rig:
        assert rig.reset_config == ResetConfig(seconds=0.5)
    # all simulated: the table is allowed, and unused (the simulator resets itself)
    path = write(tmp_path, 'task = "ball"\n[stage]\nkind = "sim"\n[sensor]\nkind = "sim"\n[reset]\nseconds = 0.5\n')
    with open_rig(path) as rig:
        assert rig.reset_config is None and reset_for(rig).__name__ == "sim_reset"
    with open_rig("sim:ball:ideal") as rig:
        assert rig.reset_config is None


# ---------------------------------------------------------------------- reset_for
def test_a_simulated_rig_gets_the_simulators_seeded_reset():
    with open_rig("sim:ball:ideal", seed=3) as rig:
        hook = reset_for(rig, ask=lambda message: pytest.fail("the simulator needs nobody"))
        hook(rig, np.random.default_rng(7))
        first = rig.ground_truth().object_pos_mm.copy()
        hook(rig, np.random.default_rng(8))
        other = rig.ground_truth().object_pos_mm.copy()
        hook(rig, np.random.default_rng(7))
        np.testing.assert_array_equal(rig.ground_truth().object_pos_mm, first)
    assert not np.array_equal(first, other)


def test_wait_lifts_the_real_stage_and_waits(tmp_path, device):
    video = make_video(tmp_path / "gel.avi")
    path = write(tmp_path, f'task = "ball"\n[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
                           f'start_mm = [-1.0, -1.0, -1.0]\n[sensor]\nkind = "camera"\ndevice = "{video}"\n'
                           '[reset]\nkind = "wait"\nseconds = 0.3\n')
    with open_rig(path) as rig:
        rig.stage.move_to(-2.0, -3.0, -4.0)
        hook = reset_for(rig)
        t0 = time.monotonic()
        hook(rig, np.random.default_rng(0))
        elapsed = time.monotonic() - t0
        np.testing.assert_allclose(rig.stage.position_mm, [-2.0, -3.0, -1.0], atol=1e-3)  # straight up
    assert elapsed >= 0.3


def test_no_reset_table_on_hardware_is_a_two_second_wait():
    hook = reset_for(bench_rig(None))
    assert isinstance(hook, WaitReset) and hook.seconds == 2.0


def test_serial_sends_the_line_and_waits_for_the_answer():
    resetter = FakeResetter(b"ok\r\n")
    try:
        rig = bench_rig(ResetConfig(kind="serial", port=resetter.port, line="RESET DIE", wait_s=2.0))
        hook = reset_for(rig)
        t0 = time.monotonic()
        hook(rig, np.random.default_rng(0))
        assert time.monotonic() - t0 < 1.0  # it went on at the answer, not at wait_s
        assert resetter.lines == ["RESET DIE"] and hook.last_answer == "ok"
        assert rig.stage.position_mm[2] == 5.0  # lifted first
        hook(rig, np.random.default_rng(1))
        assert resetter.lines == ["RESET DIE", "RESET DIE"]
    finally:
        resetter.close()


def test_serial_over_a_pyserial_url():
    hook = reset_for(bench_rig(ResetConfig(kind="serial", port="loop://", line="HOME", wait_s=1.0)))
    hook(bench_rig(None), np.random.default_rng(0))
    assert hook.last_answer == "HOME"  # loop:// hands back what was written


def test_serial_times_out_when_the_resetter_is_silent():
    resetter = FakeResetter(answer=None)
    try:
        rig = bench_rig(ResetConfig(kind="serial", port=resetter.port, wait_s=0.3))
        hook = reset_for(rig)
        t0 = time.monotonic()
        hook(rig, np.random.default_rng(0))
        elapsed = time.monotonic() - t0
        assert 0.3 <= elapsed < 1.0 and hook.last_answer is None
        assert resetter.lines == ["RESET"]
    finally:
        resetter.close()


def test_serial_on_a_port_that_cannot_be_opened(tmp_path):
    port = str(tmp_path / "ttyRESETTER")
    hook = reset_for(bench_rig(ResetConfig(kind="serial", port=port)))
    with pytest.raises(DeviceNotConnectedError) as info:
        hook(bench_rig(None), np.random.default_rng(0))
    text = str(info.value)
    assert f"could not open the resetter's port {port!r} ([reset] port)" in text and "ls /dev/ttyUSB*" in text
    with pytest.raises(DeviceNotConnectedError, match="could not open the resetter's port 'nonsense://x'"):
        SerialLineReset("nonsense://x")(bench_rig(None), np.random.default_rng(0))


def test_prompt_asks_about_the_task_after_lifting():
    asked = []
    rig = bench_rig(ResetConfig(kind="prompt"), task="stick")
    reset_for(rig, ask=lambda message: asked.append((message, rig.stage.position_mm[2])))(rig, np.random.default_rng(0))
    assert len(asked) == 1 and "stick" in asked[0][0] and asked[0][1] == 5.0


def test_prompt_without_a_terminal_is_a_config_error():
    with pytest.raises(ConfigError, match=r"kind = \"prompt\" asks a person at a terminal: run `tactile-studio "
                                          r"collect --rig rig.toml \.\.\.` \(the studio cannot prompt\)"):
        reset_for(bench_rig(ResetConfig(kind="prompt")))


# ---------------------------------------------------------------------- collection
def follower_rig_file(tmp_path, port, reset_table) -> str:
    """A real (fake) GRBL stage with the fake simulated gel following it: contact 2 mm below the start."""
    return write(tmp_path, f'task = "ball"\n[stage]\nkind = "grbl"\nport = "{port}"\n{FAST_STAGE}'
                           'start_mm = [-20.0, -20.0, -1.0]\n[sensor]\nkind = "sim"\noffset_mm = [20.0, 20.0, 3.0]\n'
                           f'[reset]\n{reset_table}\n')


def test_collect_on_a_rig_file_resets_once_per_episode(tmp_path, device, fake_sim, monkeypatch):
    hooks = []

    def counting_reset_for(rig, *, ask=None):
        hook = reset_for(rig, ask=ask)
        calls = []

        def counted(rig, rng):
            calls.append(np.asarray(rig.stage.position_mm).copy())
            hook(rig, rng)

        hooks.append((hook, calls))
        return counted

    monkeypatch.setattr(collect_module, "reset_for", counting_reset_for)
    path = follower_rig_file(tmp_path, device.port, 'kind = "wait"\nseconds = 0.0')
    final = collect(path, tmp_path / "data", CollectConfig(episodes=2, num_actions=2, action_repeat=1, seed=0))
    assert final.done == 2 and episode_indices(tmp_path / "data") == [0, 1]
    assert len(hooks) == 1
    hook, calls = hooks[0]
    assert isinstance(hook, WaitReset) and hook.seconds == 0.0 and len(calls) == 2


def test_collect_refuses_a_prompt_reset_without_ask_before_writing(tmp_path, device, fake_sim):
    path = follower_rig_file(tmp_path, device.port, 'kind = "prompt"')
    with pytest.raises(ConfigError, match="the studio cannot prompt"):
        collect(path, tmp_path / "data", CollectConfig(episodes=1, num_actions=2, seed=0))
    assert not (tmp_path / "data" / "meta.json").exists()


def test_the_collect_command_prompts_and_eof_stops_cleanly(tmp_path, device, fake_sim, monkeypatch, capsys):
    from tactile_studio.cli import main

    asked = []

    def fake_input(prompt):
        asked.append(prompt)
        if len(asked) > 1:
            raise EOFError
        return ""

    monkeypatch.setattr("builtins.input", fake_input)
    path = follower_rig_file(tmp_path, device.port, 'kind = "prompt"')
    out = tmp_path / "data"
    assert main(["collect", "--rig", path, "--episodes", "3", "--steps", "2", "--out", str(out)]) == 130
    assert asked[0] == "reset the ball to its start position under the lifted sensor — press Enter when done "
    assert len(asked) == 2 and episode_indices(out) == [0]
    assert "stopping at the reset prompt" in capsys.readouterr().out
