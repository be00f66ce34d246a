"""The finger may leave the object and press again (issue 24, part 1), through the public API.

A run's and a collection episode's z keep to a window around first contact: up to the task's
ceiling above it (off the object), down to a floor below it, inside the travel box and under
the force limit. Before lift-off a depth band 0.15-1.4 mm below first contact held every step
pressed, so each test here failed on that code.
"""

import numpy as np
import pytest

from tactile_studio.control import ControlStep
from tactile_studio.control.episode import RigSession, RunConfig, run_episode
from tactile_studio.control.records import truth_dict
from tactile_studio.errors import ConfigError
from tactile_studio.rig import open_rig
from tactile_studio.tasks import task_spec


class Script:
    """A controller that plays a fixed list of actions (then holds still)."""

    name = "script"

    def __init__(self, actions):
        self.actions = [np.asarray(a, dtype=float) for a in actions]

    def reset(self, goal, background):
        pass

    def act(self, obs):
        a = self.actions[obs.step] if obs.step < len(self.actions) else np.zeros(3)
        return ControlStep(action_mm=a)


LIFT, PRESS = (0.0, 0.0, 6.0), (0.0, 0.0, -6.0)
OFF_N = 0.02  # a lifted gel's reading: the bench gel's relaxation fades within a second


def test_a_stick_run_lifts_off_moves_4_mm_and_presses_again():
    with open_rig("sim:stick", seed=0) as rig:
        record = run_episode(rig, Script([LIFT, (4.0, 0.0, 0.0), PRESS]), rig.sensor.read(),
                             config=RunConfig(steps=3), rng=np.random.default_rng(0))
    a = record.arrays
    force, pos = a["force_n"], a["positions_mm"]
    ceiling = task_spec("stick").ceiling_mm
    assert force[0] > 0.05, "the run starts pressed"
    # the lift: off the cap, no imprint, no force (the relaxing gel's last 0.01 N, under the 0.05 N
    # contact threshold); the ceiling is 2 mm over first contact
    assert force[1] < OFF_N and force[2] < OFF_N
    assert np.isnan(a["truth_centroid_mm"][1]).all() and np.isnan(a["truth_centroid_mm"][2]).all()
    assert pos[1, 2] - pos[0, 2] == pytest.approx(a["actions_mm"][0, 2], abs=1e-3)
    assert 1.0 < pos[1, 2] - pos[0, 2] <= ceiling + 1.0 + 1e-3  # pressed 0.3-1.0 mm at the start
    assert pos[2, 0] - pos[1, 0] == pytest.approx(4.0, abs=0.05)
    # pressed again: contact, under the force limit
    assert 0.05 < force[3] <= 6.0 and not np.isnan(a["truth_centroid_mm"][3]).any()
    assert pos[3, 2] < pos[1, 2] - 1.0


def _steps_with_a_lift(first_drag, reposition, second_drag):
    return [first_drag, LIFT, (*reposition, 0.0), PRESS, second_drag]


def test_a_stick_goal_made_with_a_lift_is_reached_by_a_scripted_lift_reposition_press():
    # The goal: press, deflect, lift (the springs centre the stick), move, press, deflect another way.
    moves = _steps_with_a_lift((3.0, 0.0, 0.0), (-4.0, 3.0), (0.0, -3.0, 0.0))
    with open_rig("sim:stick", seed=0) as rig:
        session = RigSession(rig, RunConfig())
        session.start(np.random.default_rng(5))
        for m in moves:
            session.move(m)
        goal, goal_truth = rig.sensor.read(), truth_dict(rig.ground_truth())
        session.lift()
        # From a fresh start (another start jitter and press depth), the same script reaches it...
        record = run_episode(rig, Script(moves), goal, config=RunConfig(steps=len(moves)),
                             rng=np.random.default_rng(6), goal_truth=goal_truth)
        # ...where the same deflections without the lift (dragging across the cap) do not.
        no_lift = run_episode(rig, Script([moves[0], moves[2], moves[4]]), goal, config=RunConfig(steps=3),
                              rng=np.random.default_rng(6), goal_truth=goal_truth)
    assert record.arrays["force_n"][2] < OFF_N  # the lift left the cap
    assert record.metrics["deflection_err_deg"] < 3.0, record.metrics
    assert record.arrays["force_n"][-1] > 0.05  # pressed on the cap at the end, as the goal
    assert no_lift.metrics["deflection_err_deg"] > record.metrics["deflection_err_deg"] + 3.0, no_lift.metrics


@pytest.mark.parametrize("task", ["stick", "die", "ball"])
def test_random_lifts_and_presses_keep_to_the_box_the_ceiling_and_the_force_limit(task):
    rng = np.random.default_rng(1)
    bound = task_spec(task).action_z_mm  # up by the bound for three steps, down for three, again
    xy = 2.0 if task == "ball" else 6.0  # a ball dragged far while lifted rolls out from under the finger
    actions = [(*rng.uniform(-xy, xy, size=2), bound if (i // 3) % 2 == 0 else -bound) for i in range(16)]
    with open_rig(f"sim:{task}", seed=1) as rig:
        limits = rig.stage.limits
        record = run_episode(rig, Script(actions), rig.sensor.read(), config=RunConfig(steps=16),
                             rng=np.random.default_rng(2))
    a = record.arrays
    pos = a["positions_mm"]
    assert np.all(a["force_n"] <= RunConfig().max_force_n + 1e-6)
    lo, hi = np.array([limits.x_mm, limits.y_mm, limits.z_mm]).T
    assert np.all(pos >= lo - 1e-6) and np.all(pos <= hi + 1e-6)
    # never higher than the ceiling over first contact (the start is pressed 0.3-1.0 mm past it)
    assert np.all(pos[:, 2] <= pos[0, 2] + 1.0 + task_spec(task).ceiling_mm + 1e-3)
    off = a["force_n"] < OFF_N
    assert off.any() and (~off[1:]).any(), "the run both left the object and pressed it again"


def test_a_z_bound_or_ceiling_the_travel_box_cannot_hold_is_refused_before_anything_moves():
    with open_rig("sim:ball", seed=0) as rig:
        start = rig.stage.position_mm.copy()
        span = rig.stage.limits.z_mm[1] - rig.stage.limits.z_mm[0]
        with pytest.raises(ConfigError, match="more than the travel box's whole z range"):
            run_episode(rig, Script([]), rig.sensor.read(), config=RunConfig(steps=1, action_z_mm=span + 1),
                        rng=np.random.default_rng(0))
        with pytest.raises(ConfigError, match="need .* mm of z travel"):
            run_episode(rig, Script([]), rig.sensor.read(), config=RunConfig(steps=1, ceiling_mm=span),
                        rng=np.random.default_rng(0))
        np.testing.assert_allclose(rig.stage.position_mm, start, atol=1e-6)
        # a ceiling that fits the box's span but not above this contact: refused at first contact, lifted
        with pytest.raises(ConfigError, match="lies above the travel box's top"):
            run_episode(rig, Script([]), rig.sensor.read(), config=RunConfig(steps=1, ceiling_mm=span - 2.0),
                        rng=np.random.default_rng(0))
        assert rig.force_n() < OFF_N
