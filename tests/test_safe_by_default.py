"""Safe by default (issue 23): the contact guard on without a [guard] table, a failed run that
lifts the sensor and keeps its steps, a lost port that keeps them too, a broken model refused,
and no command overwriting a file it reads."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tactile_studio.control import ControlStep
from tactile_studio.control.episode import RunConfig, run_episode
from tactile_studio.control.records import read_run, write_run
from tactile_studio.data.episodes import read_meta
from tactile_studio.errors import ConfigError, ContactLimitError, RecordingError
from tactile_studio.model.checkpoint import export_model, load_predictor, save_checkpoint
from tactile_studio.rig import open_rig
from tactile_studio.rig.guard import GuardedStage
from tests.rig_files import FAST_STAGE, device, write  # noqa: F401  (device: a fixture)

REPO = Path(__file__).resolve().parents[1]


class FailsAt:
    """A controller that steps +0.5 mm in x and raises at step ``at`` (or calls ``hook`` there)."""

    name = "fails"

    def __init__(self, at: int, hook=None):
        self.at, self.hook = at, hook

    def reset(self, goal, background):
        pass

    def act(self, obs):
        if obs.step == self.at:
            if self.hook is None:
                raise ValueError("the controller broke")
            self.hook()
        return ControlStep(action_mm=np.array([0.5, 0.0, 0.0]))


def test_a_minimal_rig_file_guards_a_descent_into_the_object(tmp_path, device):  # noqa: F811
    # No [guard] table; the simulated gel follows the fake board, its start 8.5 mm above the ball's top.
    path = write(tmp_path, f'task = "ball"\n[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
                           '[sensor]\nkind = "sim"\noffset_mm = [0.0, 0.0, 8.5]\n')
    with open_rig(path) as rig:
        assert isinstance(rig.stage, GuardedStage) and rig.warnings == []
        with pytest.raises(ContactLimitError, match="contact guard: (force|image deviation)"):
            rig.stage.move_to(0.0, 0.0, -19.9)
        assert -19.0 < rig.stage.position_mm[2] < -1.5  # stopped in the ball (its top at -1.5 here), far above the target
        assert rig.sensor.force_n() <= 6.0  # the default force limit where a force is known


def test_collection_on_a_simulated_rig_file_without_a_guard_table(tmp_path):
    from tactile_studio.data.collect import CollectConfig, collect

    path = write(tmp_path, 'task = "die"\n[stage]\nkind = "sim"\n[sensor]\nkind = "sim"\n')
    collect(path, tmp_path / "d", CollectConfig(episodes=3))  # the rig's guard and the protocol's as one
    assert read_meta(tmp_path / "d").episodes == 3


def test_a_rig_file_that_turns_the_guard_off_says_so(tmp_path, device):  # noqa: F811
    path = write(tmp_path, f'task = "ball"\n[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
                           '[sensor]\nkind = "sim"\n[guard]\nenabled = false\n')
    with open_rig(path) as rig:
        assert not isinstance(rig.stage, GuardedStage)
        assert any("contact guard is off" in w for w in rig.warnings)


def test_a_controller_that_raises_mid_run_lifts_the_sensor_and_keeps_the_steps(tmp_path):
    with open_rig("sim:ball:ideal", seed=0) as rig:
        goal = rig.sensor.read()
        record = run_episode(rig, FailsAt(3), goal, config=RunConfig(steps=10), rng=np.random.default_rng(0))
        z_end = rig.stage.position_mm[2]
        assert z_end == pytest.approx(rig.start_mm[2], abs=1e-3)  # lifted back to the start height
        assert rig.force_n() < 0.05  # out of contact (the contact test's threshold)
    assert record.steps == 3 and "ValueError: the controller broke" in record.info["failed"]
    assert len(record.arrays["frames"]) == 4 and record.info["end_position_mm"][2] == pytest.approx(z_end)
    run_dir = write_run(tmp_path / "runs" / "r", record)
    run = read_run(run_dir)
    assert run.info["failed"] and run.steps == 3
    from tactile_studio.studio.compare import run_row
    from tactile_studio.studio.recordings import run_summary

    assert "(**failed**)" in run_summary(run_dir, run) and "the controller broke" in run_summary(run_dir, run)
    assert run_row(run_dir, tmp_path / "runs").ended == "failed"  # Review's comparison says so too


def test_a_port_lost_mid_run_keeps_the_steps_so_far(tmp_path, device):  # noqa: F811
    # the simulated sensor starts 8.5 mm over the bowl as ever, 3 mm below the top of the travel: room for the ceiling
    path = write(tmp_path, f'task = "ball"\n[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
                           'start_mm = [0.0, 0.0, -3.0]\n[sensor]\nkind = "sim"\noffset_mm = [0.0, 0.0, 11.5]\n')
    with open_rig(path) as rig:
        goal = rig.sensor.read()
        record = run_episode(rig, FailsAt(4, hook=device.unplug), goal, config=RunConfig(steps=10),
                             rng=np.random.default_rng(0))
    assert record.info["failed"] and record.steps == 4
    assert "end_position_mm" not in record.info  # the port is gone: it could not lift, and says so in the log
    assert read_run(write_run(tmp_path / "run", record)).steps == 4


def _nan_model(tmp_path) -> Path:
    model = load_predictor("ball")
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    path = tmp_path / "nan.pt"
    save_checkpoint(path, model, dataset=model.dataset_meta)
    return path


def test_a_model_with_nan_weights_is_refused_at_load(tmp_path):
    with pytest.raises(RecordingError, match="not finite"):
        load_predictor(_nan_model(tmp_path), task="ball")


def test_a_planner_whose_predictions_are_not_finite_fails_the_run_and_lifts(tmp_path):
    from tactile_studio.control.registry import build_controller

    predictor = load_predictor("ball", task="ball")
    controller = build_controller("mpc", task="ball", level="bench", predictor=predictor,
                                  rng=np.random.default_rng(0))
    with torch.no_grad():  # weights that turn NaN after the load checks (a model that diverges)
        next(predictor.parameters()).fill_(float("nan"))
    with open_rig("sim:ball", seed=0) as rig:
        record = run_episode(rig, controller, rig.sensor.read(), config=RunConfig(steps=3),
                             rng=np.random.default_rng(0))
        assert rig.force_n() < 0.05  # out of contact (the contact test's threshold)
    assert record.steps == 1 and "not finite" in record.info["failed"]  # step 0 is the zero first action


def test_the_mpc_command_refuses_a_nan_model_before_moving(tmp_path):
    goal = tmp_path / "g.png"
    with open_rig("sim:ball", seed=0) as rig:
        from tactile_studio.imageio import write_png

        write_png(goal, rig.sensor.read())
    out = subprocess.run([sys.executable, "-m", "tactile_studio.cli", "mpc", "--rig", "sim:ball", "--goal",
                          str(goal), "--model", str(_nan_model(tmp_path)), "--steps", "3", "--out",
                          str(tmp_path / "run")], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode != 0 and "not finite" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "run").exists()


def test_export_never_overwrites_its_source_or_any_file(tmp_path):
    src = tmp_path / "model.pt"
    save_checkpoint(src, load_predictor("ball"), dataset=None)
    before = src.read_bytes()
    with pytest.raises(ConfigError, match="checkpoint being exported"):
        export_model(src, src)
    other = tmp_path / "other.pt"
    other.write_bytes(b"keep me")
    with pytest.raises(ConfigError, match="never overwrites"):
        export_model(src, other)
    assert src.read_bytes() == before and other.read_bytes() == b"keep me"


def test_goals_show_never_overwrites_a_file(tmp_path):
    ws = tmp_path / "ws"
    env_cmd = [sys.executable, "-m", "tactile_studio.cli", "goals"]
    made = subprocess.run(env_cmd + ["capture", "--rig", "sim:ball", "--dir", str(ws), "--name", "a"],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert made.returncode == 0, made.stderr
    image = next(ws.glob("a*.png"))
    before = image.read_bytes()
    shown = subprocess.run(env_cmd + ["show", "a", "--dir", str(ws), "--out", str(image)],
                           capture_output=True, text=True, cwd=REPO, timeout=120)
    assert shown.returncode != 0 and "never overwrites" in shown.stderr and "Traceback" not in shown.stderr
    assert image.read_bytes() == before
    assert json.loads((ws / "a.json").read_text())  # the goal itself untouched


def test_a_one_episode_dataset_trains_to_a_report(tmp_path):
    from tactile_studio.data.collect import CollectConfig, collect

    collect("sim:ball:ideal", tmp_path / "d", CollectConfig(episodes=1))
    out = subprocess.run([sys.executable, "-m", "tactile_studio.cli", "train", "--data", str(tmp_path / "d"),
                          "--out", str(tmp_path / "m"), "--config", "tiny", "--steps", "2", "--batch-size", "2"],
                         capture_output=True, text=True, cwd=REPO, timeout=300)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    report = json.loads((tmp_path / "m" / "eval.json").read_text())
    assert report["split"] == "train" and "too few episodes" in report["note"]
    assert (tmp_path / "m" / "strip.png").is_file()


def test_a_workspace_that_is_a_file_is_a_clear_error(tmp_path):
    file = tmp_path / "ws"
    file.write_text("not a folder")
    out = subprocess.run([sys.executable, "-m", "tactile_studio.cli", "--workspace", str(file), "--port", "0"],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode != 0 and "is a file, not a directory" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize("device_name, said", [("nope", "unknown device"), ("cuda:0", "CUDA"), ("mps", "cpu")])
def test_train_refuses_a_device_this_machine_lacks(device_name, said):
    from tactile_studio.model.train import TrainConfig

    if device_name.startswith("cuda") and torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(ConfigError, match=said):
        TrainConfig(device=device_name)
    with pytest.raises(ConfigError, match="at most 4096"):
        TrainConfig(batch_size=100_000_000)


def _capture(ws: Path, rig: str, name: str) -> Path:
    made = subprocess.run([sys.executable, "-m", "tactile_studio.cli", "goals", "capture", "--rig", rig, "--dir",
                           str(ws), "--name", name, "--press", "0.5"], capture_output=True, text=True, cwd=REPO,
                          timeout=120)
    assert made.returncode == 0, made.stderr
    return ws / f"{name}.png"


def test_mpc_reads_a_stored_goals_sidecar_its_task_and_its_truth(tmp_path):
    ws = tmp_path / "goals"
    stick, ball = _capture(ws, "sim:stick", "s"), _capture(ws, "sim:ball", "b")
    cmd = [sys.executable, "-m", "tactile_studio.cli", "mpc", "--rig", "sim:ball", "--controller", "centroid",
           "--steps", "2"]
    refused = subprocess.run(cmd + ["--goal", str(stick), "--out", str(tmp_path / "r1")], capture_output=True,
                             text=True, cwd=REPO, timeout=120)
    assert refused.returncode != 0 and "'stick' task" in refused.stderr and "Traceback" not in refused.stderr
    ran = subprocess.run(cmd + ["--goal", str(ball), "--out", str(tmp_path / "r2")], capture_output=True, text=True,
                         cwd=REPO, timeout=120)
    assert ran.returncode == 0, ran.stderr
    assert "centroid distance" in ran.stdout and read_run(tmp_path / "r2").metrics["l2_mm"] is not None


GRBL = '[stage]\nkind = "grbl"\nport = "/dev/ttyUSB0"\n'
CAMERA = '[sensor]\nkind = "camera"\n'


@pytest.mark.parametrize("text, key", [
    (GRBL + "command_timeout_s = 1e12\n" + CAMERA, "command_timeout_s"),
    (GRBL + "poll_interval_s = 1e12\n" + CAMERA, "poll_interval_s"),
    (GRBL + "baud = 12345678901234567890\n" + CAMERA, "baud"),
    (GRBL + CAMERA + '[reset]\nkind = "wait"\nseconds = 1e12\n', "seconds"),
])
def test_huge_numbers_in_a_rig_file_are_clear_errors(tmp_path, text, key):
    from tactile_studio.rig.config import load_rig_config

    with pytest.raises(ConfigError, match=rf"{key} must be .*at most|{key} must be a number from 0 to"):
        load_rig_config(write(tmp_path, text))


@pytest.mark.parametrize("edit, said", [
    (lambda s: s.update(runs=5), "'runs' must be a list"),
    (lambda s: s["stages"].update({"collect:ball": {"status": "done", "wall_s": "abc"}}), "wall_s must be a number"),
    (lambda s: s.update(format=99), "format 99"),
])
def test_a_damaged_reproduce_state_is_a_clear_error(tmp_path, edit, said):
    from tactile_studio.bench.reproduce import STATE_FILE, Plan, Settings, open_state, save_state

    plan = Plan(fraction=0.1)
    state = open_state(tmp_path, plan, Settings())
    edit(state)
    save_state(tmp_path, state)
    with pytest.raises(RecordingError, match=said):
        open_state(tmp_path, plan, Settings())
    assert (tmp_path / STATE_FILE).is_file()  # refused, never rewritten


def test_a_prompt_reset_with_stdin_closed_is_a_clear_error(tmp_path, device):  # noqa: F811
    path = write(tmp_path, f'task = "ball"\n[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
                           '[sensor]\nkind = "sim"\n[reset]\nkind = "prompt"\n')
    out = subprocess.run(["bash", "-c", f'"{sys.executable}" -m tactile_studio.cli collect --rig "{path}" '
                          f'--out "{tmp_path / "d"}" --episodes 1 0<&-'], capture_output=True, text=True,
                         cwd=REPO, timeout=120)
    assert out.returncode != 0 and "standard input is closed" in out.stderr and "Traceback" not in out.stderr


def test_collect_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    from tactile_studio.data.collect import CollectConfig, collect

    goals = tmp_path / "goals"
    goals.mkdir()
    (goals / "g.json").write_text("{}")
    with pytest.raises(ConfigError, match="holds files but no dataset"):
        collect("sim:ball:ideal", goals, CollectConfig(episodes=1, num_actions=2))
    assert sorted(p.name for p in goals.iterdir()) == ["g.json"]


def test_an_empty_goal_name_is_refused(tmp_path):
    out = subprocess.run([sys.executable, "-m", "tactile_studio.cli", "goals", "capture", "--dir", str(tmp_path),
                          "--name", ""],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode != 0 and "Traceback" not in out.stderr and "name" in out.stderr


def test_a_studio_job_that_fails_with_the_sensor_pressed_lifts_it_before_reporting(tmp_path):
    from tactile_studio.studio.job_runner import Job, JobRunner
    from tactile_studio.studio.state import StudioState

    with open_rig("sim:ball:ideal", seed=0) as rig:
        state = StudioState(rig, tmp_path)
        try:
            seen_at_failure = []
            runner = JobRunner(state.hardware, after_failure=lambda job: (state.lift_clear(),
                                                                           seen_at_failure.append(rig.force_n())))

            def presses_then_breaks(progress, cancel):
                rig.press(0.8)
                assert rig.force_n() > 0.1
                raise RuntimeError("the job broke with the sensor pressed")

            runner.submit(Job("press", presses_then_breaks, uses_hardware=True))
            status = runner.wait(30)
            assert status.state == "failed" and "broke" in status.error
            assert seen_at_failure and seen_at_failure[0] < 0.05  # lifted before the failure was published
            assert rig.stage.position_mm[2] == pytest.approx(rig.start_mm[2], abs=1e-3)
        finally:
            state.close()


def test_a_collection_episode_that_fails_lifts_the_sensor_before_reporting(monkeypatch):
    from tactile_studio.data.collect import CollectConfig, collect_episode

    with open_rig("sim:ball:ideal", seed=0) as rig:
        read, calls = rig.sensor.read, []

        def breaks_after_a_few(*args):
            calls.append(1)
            if len(calls) > 12:  # past the press: the sensor is in the ball
                raise OSError("the camera was unplugged")
            return read(*args)

        monkeypatch.setattr(rig.sensor, "read", breaks_after_a_few)
        with pytest.raises(OSError, match="unplugged"):
            collect_episode(rig, CollectConfig(episodes=1), np.random.default_rng(0))
        assert rig.force_n() < 0.05 and rig.stage.position_mm[2] == pytest.approx(rig.start_mm[2], abs=1e-3)
