"""Recorded runs: written whole or not at all, read back, goal images checked."""

import json

import cv2
import numpy as np
import pytest

from tactile_studio.control.cem import CEMConfig
from tactile_studio.control.centroid import CentroidConfig, CentroidController
from tactile_studio.control.episode import RunConfig, run_episode
from tactile_studio.control.mpc import MPCConfig, TactileMPC
from tactile_studio.control.records import goal_from_file, list_runs, read_run, write_run
from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.rig import open_rig
from tests.fakes.predictors import ShiftPredictor


@pytest.fixture(scope="module")
def mpc_record():
    with open_rig("sim:ball", seed=0) as rig:
        rig.press(0.6)
        rig.stage.move_by(2.0, 1.0, 0.0)
        goal = rig.sensor.read()
        mpc = TactileMPC(ShiftPredictor(background=rig.sensor.background()), MPCConfig(cem=CEMConfig(samples=20)),
                         rng=np.random.default_rng(0))
        steps = []
        record = run_episode(rig, mpc, goal, config=RunConfig(steps=3), rng=np.random.default_rng(1),
                             progress=lambda i, answer, frame: steps.append(i))
    assert steps == [0, 1, 2]
    return record


def test_run_directory_round_trip(tmp_path, mpc_record):
    run_dir = write_run(tmp_path / "runs" / "r1", mpc_record)
    assert sorted(p.name for p in run_dir.iterdir()) == ["arrays.npz", "goal.png", "goal_model.png", "run.json"]
    back = read_run(run_dir)
    assert back.controller == "mpc" and back.rig == "sim:ball:bench" and back.steps == 3
    np.testing.assert_array_equal(back.goal, mpc_record.goal)
    assert back.goal_model.shape == (48, 64, 3)
    for name, arr in mpc_record.arrays.items():
        np.testing.assert_array_equal(back.arrays[name], arr)
    a = back.arrays
    assert a["frames"].shape == (4, 48, 64, 3) and a["actions_mm"].shape == (3, 3)
    assert a["predictions"].shape == (3, 15, 24, 32, 3) and np.isnan(a["plans_mm"][0]).all()
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["costs"][0] is None and meta["metrics"]["mse"] >= 0 and meta["metrics"]["l2_mm"] is None
    assert list_runs(tmp_path) == [run_dir]
    with pytest.raises(RecordingError, match="already exists"):
        write_run(run_dir, mpc_record)


def test_a_failed_write_leaves_nothing(tmp_path, mpc_record, monkeypatch):
    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError, match="disk full"):
        write_run(tmp_path / "r2", mpc_record)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RecordingError, match="not a complete run"):
        read_run(tmp_path / "r2")


@pytest.mark.parametrize("damage, message", [
    (lambda d: (d / "run.json").write_text("[]"), "expected an object"),
    (lambda d: (d / "run.json").write_text('{"controller": 3, "rig": "sim:ball"}'), "'controller' is 3"),
    (lambda d: (d / "run.json").write_text('{"steps": 3}'), "names no controller"),
    (lambda d: (d / "arrays.npz").write_bytes((d / "arrays.npz").read_bytes()[:200]), "unreadable run"),
])
def test_a_damaged_run_is_a_clear_error(tmp_path, mpc_record, damage, message):
    run_dir = write_run(tmp_path / "r3", mpc_record)
    damage(run_dir)
    with pytest.raises(RecordingError, match=message):
        read_run(run_dir)


def test_centroid_run_has_no_predictions():
    with open_rig("sim:ball", seed=0) as rig:
        rig.press(0.6)
        goal = rig.sensor.read()
        record = run_episode(rig, CentroidController(CentroidConfig()), goal, config=RunConfig(steps=2),
                             rng=np.random.default_rng(1))
    assert "predictions" not in record.arrays and record.arrays["costs"].shape == (2,)
    assert np.all(np.abs(record.arrays["actions_mm"][:, :2]) <= 6.0)


def test_goal_files(tmp_path):
    native = (240, 320)
    img = np.zeros((480, 640, 3), np.uint8)
    img[:, :, 0] = 200  # red in RGB
    cv2.imwrite(str(tmp_path / "big.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    goal, warning = goal_from_file(tmp_path / "big.png", native)
    assert goal.shape == (240, 320, 3) and goal[0, 0, 0] == 200 and "resized" in warning
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((48, 64, 3), np.uint8))
    assert goal_from_file(tmp_path / "small.png", native)[1] is None
    cv2.imwrite(str(tmp_path / "square.png"), np.zeros((100, 100, 3), np.uint8))
    with pytest.raises(ConfigError, match="cannot be a frame"):
        goal_from_file(tmp_path / "square.png", native)
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(RecordingError, match="not an image"):
        goal_from_file(tmp_path / "text.png", native)
    with pytest.raises(RecordingError, match="no such"):
        goal_from_file(tmp_path / "missing.png", native)


@pytest.mark.parametrize("depth", [0.4, 0.9])
def test_a_run_presses_as_deep_as_data_collection_does(depth):
    """A run's first press goes the drawn depth past first contact, as collection's does, also beyond
    the 0.5 mm bound of one z action (the models learned from presses of 0.3-1.0 mm)."""
    from tactile_studio.control.episode import RigSession
    from tactile_studio.rig.contact import press_to_contact

    cfg = RunConfig(press_depth_mm=(depth, depth), start_jitter_mm=0.0)
    with open_rig("sim:ball:ideal", seed=0) as rig:
        session = RigSession(rig, cfg)
        session.start(np.random.default_rng(0))
        pressed_z = rig.stage.position_mm[2]
        session.lift()
        rig.reset(np.random.default_rng(0))
        rig.stage.move_to(*rig.start_mm)
        contact_z = press_to_contact(rig.stage, session.in_contact, cfg)
    assert pressed_z == pytest.approx(contact_z - depth, abs=0.02)
