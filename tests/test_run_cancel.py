"""Cancel and STOP inside the runner: no move after a cancel, the sensor lifted, the run so far
recorded; the same for the CLI's Ctrl-C and the studio's Cancel."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest

from tactile_studio.control import ControlStep
from tactile_studio.control.episode import RunCancelled, RunConfig, run_episode
from tactile_studio.rig import open_rig


class Scripted:
    """A controller that steps +1 mm in x and calls ``hook(step)`` while it "decides"."""

    name = "scripted"

    def __init__(self, hook=lambda step: None):
        self.hook = hook

    def reset(self, goal, background):
        pass

    def act(self, obs):
        self.hook(obs.step)
        return ControlStep(action_mm=np.array([1.0, 0.0, 0.0]))


def test_a_cancel_while_the_controller_decides_drops_its_move_and_lifts_the_sensor():
    cancel = threading.Event()
    with open_rig("sim:ball:ideal", seed=0) as rig:
        moves = []
        real_move = rig.stage.move_to
        rig.stage.move_to = lambda *xyz: (moves.append(xyz), real_move(*xyz))[1]

        def hook(step):
            if step == 2:
                cancel.set()
                moves.clear()  # from here on, only the lift may move the stage

        record = run_episode(rig, Scripted(hook), rig.sensor.read(), config=RunConfig(steps=10),
                             rng=np.random.default_rng(0), cancel=cancel)
        end = rig.stage.position_mm
    assert record.info["cancelled"] and record.steps == 2  # steps 0 and 1 ran; step 2's answer was dropped
    assert len(moves) == 1 and moves[0][2] > record.arrays["positions_mm"][-1][2]  # one move: straight up
    np.testing.assert_allclose(moves[0][:2], record.arrays["positions_mm"][-1][:2], atol=0.05)
    assert end[2] >= rig.world.task.start_mm[2] - 0.02  # the servo sits within ~0.02 mm of its target
    assert record.info["end_position_mm"][2] == pytest.approx(end[2])


def test_a_cancel_before_the_first_step_is_refused_with_nothing_to_record():
    cancel = threading.Event()
    cancel.set()
    with open_rig("sim:ball:ideal", seed=0) as rig, pytest.raises(RunCancelled, match="before the run started"):
        run_episode(rig, Scripted(), rig.sensor.read(), rng=np.random.default_rng(0), cancel=cancel)


def test_a_stop_during_a_run_ends_it_where_the_stage_stopped():
    with open_rig("sim:ball:ideal", seed=0) as rig:
        def hook(step):
            if step == 3:
                rig.stage.stop()  # STOP from the studio: the stage locks; the next move raises

        record = run_episode(rig, Scripted(hook), rig.sensor.read(), config=RunConfig(steps=10),
                             rng=np.random.default_rng(0))
        assert rig.stage.state == "locked"
    assert record.steps == 3 and "stopped" in record.info["stopped"] and not record.info["cancelled"]
    assert "end_position_mm" not in record.info  # not lifted: a stopped stage stays where it is


def test_ctrl_c_during_the_mpc_command_lifts_the_sensor_and_writes_the_run_so_far(tmp_path):
    goal = tmp_path / "goal.png"
    cv2.imwrite(str(goal), np.full((48, 64, 3), 90, np.uint8))
    out = tmp_path / "run"
    env = {**os.environ, "MUJOCO_GL": "disable", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "tactile_studio.cli", "mpc", "--rig", "sim:ball:ideal",
                             "--controller", "centroid", "--steps", "400", "--goal", str(goal), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 120
        for line in proc.stdout:  # wait until the run is under way
            if line.startswith("step  3:") or time.monotonic() > deadline:
                break
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "stopping before the next move" in err and "cancelled after" in err
    meta = json.loads((out / "run.json").read_text())
    assert meta["info"]["cancelled"] and 3 <= meta["steps"] < 400
    assert meta["info"]["end_position_mm"][2] >= 8.5 - 0.02  # lifted to the ball's start height
