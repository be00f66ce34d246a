"""The centroid baseline: image convention, and it moves the ball's contact toward its goal."""

import numpy as np
import pytest

from tactile_studio.control import Observation
from tactile_studio.control.centroid import TASK_GAINS, CentroidConfig, CentroidController, centroid_xy_px
from tactile_studio.control.episode import RigSession, RunConfig, run_episode, truth_dict
from tactile_studio.errors import ConfigError
from tactile_studio.rig import open_rig


def blob(col, row, size=(48, 64)):
    img = np.full((*size, 3), 100, np.uint8)
    img[row - 2:row + 3, col - 2:col + 3] = 200
    return img


def test_centroid_axes_follow_the_sensor_convention():
    bg = np.full((48, 64, 3), 100, np.uint8)
    xy = centroid_xy_px(blob(50, 10), bg, 0.1)  # right of and above the centre
    assert xy[0] > 0 and xy[1] > 0
    np.testing.assert_allclose(xy, [50 - 31.5, 23.5 - 10], atol=1e-6)
    assert centroid_xy_px(bg, bg, 0.1) is None


def test_step_points_along_the_error_with_the_signed_gain_and_is_clipped():
    bg = np.full((48, 64, 3), 100, np.uint8)
    ctrl = CentroidController(CentroidConfig(gain_mm_per_px=-1.0, max_step_mm=3.0))
    ctrl.reset(blob(40, 24), bg)
    step = ctrl.act(Observation(frame=blob(36, 24)))  # goal 4 px to the right (+x)
    np.testing.assert_allclose(step.action_mm, [-3.0, 0.0, 0.0], atol=1e-6)  # ball: move the sensor the other way
    assert step.cost == pytest.approx(4.0)
    lost = ctrl.act(Observation(frame=bg))
    assert lost.action_mm[2] < 0 and lost.info["centroid_px"] is None
    with pytest.raises(ConfigError, match="no contact"):
        ctrl.reset(bg, bg)


def test_moves_the_ball_contact_toward_its_goal():
    cfg = RunConfig(steps=5)
    with open_rig("sim:ball", seed=0) as rig:
        session = RigSession(rig, cfg)
        session.start(np.random.default_rng(3))
        session.move([3.0, -2.0, 0.0])
        goal, goal_truth = rig.sensor.read(), truth_dict(rig.ground_truth())
        session.lift()
        record = run_episode(rig, CentroidController(CentroidConfig.for_task("ball")), goal, config=cfg,
                             rng=np.random.default_rng(4), goal_truth=goal_truth)
    dist = np.linalg.norm(record.arrays["truth_centroid_mm"] - np.array(goal_truth["centroid_mm"]), axis=1)
    assert dist[0] > 1.0
    assert dist[-1] < 0.3 * dist[0]
    assert record.metrics["l2_mm"] == pytest.approx(dist[-1], abs=1e-5)
    assert TASK_GAINS["ball"] < 0  # the ball's contact moves against the sensor
