"""A plan that lifts off and presses again (issue 26): the planner finds it when the predicted frames
reward it, and the runner executes it on the stick within the force limit and the travel box."""

import numpy as np
import pytest
import torch

from tactile_studio.bench.trials import lifted_and_pressed
from tactile_studio.control import Observation
from tactile_studio.control.cem import CEMConfig
from tactile_studio.control.episode import RunConfig, run_episode
from tactile_studio.control.mpc import MPCConfig, TactileMPC
from tactile_studio.errors import ConfigError
from tactile_studio.rig import open_rig


class LiftPredictor:
    """In contact, predicts the goal image where a plan's first step rises ``rise_mm`` and a later
    one is back down where it began; off the object, once it has come down ``press_mm``; else the
    frame now: only a lift and a press reach the goal."""

    context_frames = 2
    model_size = (24, 32)
    task = "stick"

    def __init__(self, goal: np.ndarray, background: np.ndarray, rise_mm: float = 2.0, press_mm: float = 2.5):
        self.action_std_mm = np.array([3.5, 3.5, 3.5])
        self.action_bounds_mm = np.array([6.0, 6.0, 6.0])
        self.goal = self.to_model_images(goal[None])
        self.background = self.to_model_images(background[None])
        self.rise_mm, self.press_mm = rise_mm, press_mm

    def to_model_images(self, images) -> torch.Tensor:
        x = torch.as_tensor(np.asarray(images)).permute(0, 3, 1, 2).float() / 255.0
        return torch.nn.functional.interpolate(x, size=self.model_size, mode="area")

    def encode_context(self, context, past):
        return torch.nn.functional.interpolate(context[:, -1], size=self.model_size, mode="area")

    def rollout(self, state, actions):
        z = torch.cumsum(actions[..., 2], dim=1)  # (B, T) height above where the plan began
        if float((state - self.background).abs().mean()) > 0.01:  # touching: lift, then come back
            reached = (z[:, :1] >= self.rise_mm) & (z <= 0.0)
        else:  # off the object: press again
            reached = z <= -self.press_mm
        reached = reached.float()[..., None, None, None]  # (B, T, 1, 1, 1)
        now = state[:, None].expand(actions.shape[0], actions.shape[1], -1, -1, -1)
        return reached * self.goal[:, None] + (1 - reached) * now


def test_a_planned_lift_is_executed_within_the_force_limit_and_the_travel_box():
    cfg = RunConfig(steps=8)
    with open_rig("sim:stick", seed=0) as rig:
        rig.reset(np.random.default_rng(1))
        rig.press(1.0)
        rig.stage.move_by(2.0, 0.0, 0.0)  # the goal: the stick deflected
        goal = rig.sensor.read()
        predictor = LiftPredictor(goal, rig.sensor.background())
        mpc = TactileMPC(predictor, MPCConfig(cem=CEMConfig(samples=200)), rng=np.random.default_rng(0))
        plans = []
        record = run_episode(rig, mpc, goal, config=cfg, rng=np.random.default_rng(2),
                             progress=lambda step, answer, before: plans.append(answer.plan_mm))
        limits = rig.stage.limits
    planned = [p for p in plans if p is not None]
    assert any(p[0, 2] >= 2.0 for p in planned)  # the planner chose lifts
    positions = record.arrays["positions_mm"]
    assert np.all(positions[:, 0] >= limits.x_mm[0]) and np.all(positions[:, 0] <= limits.x_mm[1])
    assert np.all(positions[:, 1] >= limits.y_mm[0]) and np.all(positions[:, 1] <= limits.y_mm[1])
    assert np.all(positions[:, 2] >= limits.z_mm[0]) and np.all(positions[:, 2] <= limits.z_mm[1])
    protocol = cfg.for_task("stick")
    assert np.nanmax(record.arrays["force_n"]) <= protocol.max_force_n + 1e-6
    # the run left the stick and pressed it again, and never rose past the ceiling above first
    # contact (which lies at most the deepest start press above the first position)
    assert lifted_and_pressed(record.arrays["truth_centroid_mm"])
    ceiling = positions[0, 2] + protocol.press_depth_mm[1] + protocol.ceiling_mm
    assert positions[:, 2].max() <= ceiling + 1e-6


def test_lift_and_press_is_read_from_the_contact_of_each_frame():
    nan = [np.nan, np.nan]
    assert lifted_and_pressed(np.array([[0, 0], nan, [1, 1]], dtype=float))
    assert not lifted_and_pressed(np.array([[0, 0], [1, 1], nan], dtype=float))  # lifted and lost
    assert not lifted_and_pressed(np.array([[0, 0], [1, 1]], dtype=float))  # never lifted
    assert lifted_and_pressed(np.array([nan, [0, 0], nan, nan, [2, 2]], dtype=float))


def test_table_1_reports_the_goals_that_took_a_lift():
    from tactile_studio.bench.table1 import lift_goal_counts, lift_goals_markdown

    eps = [{"goal_lifts": True, "lifted_and_pressed": True, "deflection_err_deg": 2.0},
           {"goal_lifts": True, "lifted_and_pressed": False, "deflection_err_deg": 9.0},
           {"goal_lifts": False, "lifted_and_pressed": True, "deflection_err_deg": 1.0}]
    summary = lift_goal_counts(eps)
    assert summary == {"goals": 2, "lifted_and_pressed": 1, "deflection_reached": 1}
    assert lift_goal_counts([{"goal_lifts": False}]) is None
    line = lift_goals_markdown([{"task": "stick", "controllers": {"mpc": {"lift_goals": summary}}}])
    assert line.startswith("Stick, the 2 goals that took a lift:") and "pressed again in 1" in line


class AirPredictor(LiftPredictor):
    """The frame now while the plan stays at or below where it began, the background above it."""

    def rollout(self, state, actions):
        up = (torch.cumsum(actions[..., 2], dim=1) > 0.5).float()[..., None, None, None]
        now = state[:, None].expand(actions.shape[0], actions.shape[1], -1, -1, -1)
        return up * self.background[:, None] + (1 - up) * now


BLANK = np.full((48, 64, 3), 90, np.uint8)  # the no-contact background of these toy frames


def blob(col):
    img = BLANK.copy()
    img[21:28, col - 3:col + 4] = 220
    return img


def plan_costs(now, goal, mode, lifts):
    """The costs under ``off_contact=mode`` of plans that each change z by ``lifts[i]`` (a list of
    (block, dz) pairs) from the frame ``now``, through the AirPredictor."""
    predictor = AirPredictor(goal, BLANK)
    mpc = TactileMPC(predictor, MPCConfig(off_contact=mode, zero_first_action=False), rng=np.random.default_rng(0))
    mpc.reset(goal, BLANK)
    mpc.act(Observation(frame=now, step=0))  # sets the frame now (and its cost)
    state = predictor.encode_context(*mpc.context())
    plans = np.zeros((len(lifts), mpc.blocks, 3), np.float32)
    for plan, moves in zip(plans, lifts, strict=True):
        for block, dz in moves:
            plan[block, 2] = dz
    return mpc._costs(state, torch.from_numpy(plans))[0].numpy()


def test_off_contact_hold_scores_a_lifted_frame_as_holding_still():
    now, goal = blob(33), blob(36)  # near the goal
    hold, lift, stay_up = [], [(0, 1.0), (1, -1.0)], [(0, 1.0)]  # up off the object for a block, then back; never back
    costs = {mode: plan_costs(now, goal, mode, [hold, lift, stay_up]) for mode in ("image", "hold")}
    assert costs["image"][1] > costs["image"][0] * 1.05  # the paper's cost: near the goal a lift costs more
    assert costs["hold"][1] == pytest.approx(costs["hold"][0], rel=1e-6)  # held: as if it had stood still
    assert costs["hold"][2] > costs["hold"][0] * 1.05  # ending off the object is scored by its image
    with pytest.raises(ConfigError, match="background"):
        TactileMPC(AirPredictor(goal, BLANK), MPCConfig(off_contact="hold"),
                   rng=np.random.default_rng(0)).reset(goal, None)


def test_far_from_the_goal_the_air_is_no_cheaper_than_holding_still_under_hold():
    """The paper's cost has an air trap: far from the goal a frame with no contact (one imprint
    missing) costs less than a wrong contact (two misplaced), so staying lifted looks best."""
    now, goal = blob(15), blob(45)  # far apart
    costs = {mode: plan_costs(now, goal, mode, [[], [(0, 1.0)]]) for mode in ("image", "hold")}
    assert costs["image"][1] < costs["image"][0] * 0.8  # the trap
    assert costs["hold"][1] >= costs["hold"][0] * (1 - 1e-6)  # gone
