"""The centroid baseline: image convention, both modes, and it moves the ball's contact toward its goal."""

import numpy as np
import pytest

from tactile_studio.bench.tune_centroid import CentroidScore, default_grid, tune_centroid
from tactile_studio.control import Observation
from tactile_studio.control.centroid import (
    GAIN_GRID,
    STEP_GRID,
    CentroidConfig,
    CentroidController,
    centroid_xy_px,
)
from tactile_studio.control.episode import RigSession, RunConfig, run_episode
from tactile_studio.control.records import truth_dict
from tactile_studio.errors import ConfigError
from tactile_studio.rig import open_rig
from tactile_studio.tasks import task_spec


def blob(col, row, size=(48, 64)):
    img = np.full((*size, 3), 100, np.uint8)
    img[row - 2:row + 3, col - 2:col + 3] = 200
    return img


BG = np.full((48, 64, 3), 100, np.uint8)


def test_centroid_axes_follow_the_sensor_convention():
    xy = centroid_xy_px(blob(50, 10), BG, 0.1)  # right of and above the centre
    assert xy[0] > 0 and xy[1] > 0
    np.testing.assert_allclose(xy, [50 - 31.5, 23.5 - 10], atol=1e-6)
    assert centroid_xy_px(BG, BG, 0.1) is None


def test_proportional_step_points_along_the_error_with_the_signed_gain_and_is_clipped():
    ctrl = CentroidController(CentroidConfig(mode="proportional", gain_mm_per_px=-1.0, max_step_mm=3.0))
    assert ctrl.name == "centroid_p"
    ctrl.reset(blob(40, 24), BG)
    step = ctrl.act(Observation(frame=blob(36, 24)))  # goal 4 px to the right (+x)
    np.testing.assert_allclose(step.action_mm, [-3.0, 0.0, 0.0], atol=1e-6)  # ball: move the sensor the other way
    assert step.cost == pytest.approx(4.0)
    small = ctrl.act(Observation(frame=blob(38, 24)))  # 2 px: proportional, under the clip
    np.testing.assert_allclose(small.action_mm, [-2.0, 0.0, 0.0], atol=1e-6)
    lost = ctrl.act(Observation(frame=BG))
    assert lost.action_mm[2] < 0 and lost.info["centroid_px"] is None
    with pytest.raises(ConfigError, match="no contact"):
        ctrl.reset(BG, BG)


def test_fixed_step_has_the_same_length_far_and_near_and_stops_in_the_deadband():
    ctrl = CentroidController(CentroidConfig(mode="fixed", sign=-1, step_mm=1.5))
    assert ctrl.name == "centroid" and CentroidConfig().mode == "fixed"
    ctrl.reset(blob(40, 20), BG)
    far = ctrl.act(Observation(frame=blob(28, 28)))  # goal 12 px right, 8 px up
    near = ctrl.act(Observation(frame=blob(39, 20)))  # goal 1 px right
    assert np.linalg.norm(far.action_mm[:2]) == pytest.approx(1.5)
    np.testing.assert_allclose(far.action_mm[:2] / 1.5, -np.array([12.0, 8.0]) / np.hypot(12, 8), atol=1e-6)
    np.testing.assert_allclose(near.action_mm, [-1.5, 0.0, 0.0], atol=1e-6)
    assert far.action_mm[2] == 0.0
    np.testing.assert_allclose(ctrl.act(Observation(frame=blob(40, 20))).action_mm, 0.0)  # at the goal: stay
    plus = CentroidController(CentroidConfig(sign=1, step_mm=2.0))
    plus.reset(blob(40, 20), BG)
    np.testing.assert_allclose(plus.act(Observation(frame=blob(30, 20))).action_mm, [2.0, 0.0, 0.0], atol=1e-6)


def test_config_modes_and_task_constants():
    for level in ("ideal", "bench", "plate"):
        for task in ("ball", "stick", "die"):
            tuned = task_spec(task).tuning(level)
            fixed = CentroidConfig.for_task(task, level=level)
            assert fixed.mode == "fixed" and (fixed.sign, fixed.step_mm) == (tuned.sign, tuned.step_mm)
            assert fixed.step_mm in STEP_GRID
            prop = CentroidConfig.for_task(task, mode="proportional", level=level)
            assert prop.gain_mm_per_px == tuned.gain_mm_per_px and prop.gain_mm_per_px in GAIN_GRID
    # the values the grid searches found (docs/control.md)
    assert CentroidConfig.for_task("die", level="plate").step_mm == 2.0
    assert CentroidConfig.for_task("die", level="bench").step_mm == 0.5
    assert CentroidConfig.for_task("stick", mode="proportional", level="ideal").gain_mm_per_px == -0.5
    assert CentroidConfig.for_task("die") == CentroidConfig.for_task("die", level="bench")  # the default level
    assert CentroidConfig.for_task("ball", step_mm=2.0).step_mm == 2.0
    ball = task_spec("ball").tuning("bench")
    assert ball.sign < 0 and ball.gain_mm_per_px < 0  # the ball's contact moves against the sensor
    with pytest.raises(ConfigError, match="unknown task 'marble'"):
        CentroidConfig.for_task("marble")  # not silently the ball's
    for bad in ({"mode": "pid"}, {"sign": 0}, {"sign": 2}, {"step_mm": 0.0}, {"step_mm": float("nan")}):
        with pytest.raises(ConfigError):
            CentroidConfig(**bad)


def test_tuning_grids_and_scores():
    fixed = default_grid("fixed")
    assert len(fixed) == 2 * len(STEP_GRID) and set(np.abs(fixed)) == set(STEP_GRID) and min(fixed) < 0 < max(fixed)
    cfg = CentroidScore("fixed", -1.5, None, None, None).config()
    assert (cfg.mode, cfg.sign, cfg.step_mm) == ("fixed", -1, 1.5)
    assert CentroidScore("proportional", -0.5, None, None, None).config().gain_mm_per_px == -0.5
    with pytest.raises(ConfigError):
        default_grid("pid")
    best, scores = tune_centroid("ball", mode="fixed", episodes=2, grid=(-1.0, 1.0), run_cfg=RunConfig(steps=3))
    assert [s.value for s in scores] == [-1.0, 1.0]
    assert best.value == -1.0 and scores[0].median_l2_mm < scores[1].median_l2_mm


@pytest.mark.parametrize("mode", ["fixed", "proportional"])
def test_moves_the_ball_contact_toward_its_goal(mode):
    cfg = RunConfig(steps=20 if mode == "fixed" else 8)  # a fixed 0.5 mm step moves the contact 0.25 mm a step
    with open_rig("sim:ball", seed=0) as rig:
        session = RigSession(rig, cfg)
        session.start(np.random.default_rng(3))
        session.move([3.0, -2.0, 0.0])
        goal, goal_truth = rig.sensor.read(), truth_dict(rig.ground_truth())
        session.lift()
        record = run_episode(rig, CentroidController(CentroidConfig.for_task("ball", mode=mode)), goal, config=cfg,
                             rng=np.random.default_rng(4), goal_truth=goal_truth)
    dist = np.linalg.norm(record.arrays["truth_centroid_mm"] - np.array(goal_truth["centroid_mm"]), axis=1)
    assert dist[0] > 1.0
    assert dist[-1] < 0.3 * dist[0]
    assert record.metrics["l2_mm"] == pytest.approx(dist[-1], abs=1e-5)
    assert record.controller == ("centroid" if mode == "fixed" else "centroid_p")
