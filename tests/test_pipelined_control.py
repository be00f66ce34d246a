"""Planning the next step while the stage moves (issue 26): the real frame replaces the predicted one
as soon as it arrives, and the planning stops for it."""

import threading
import time

import numpy as np
import pytest
import torch

from tactile_studio.control import Observation
from tactile_studio.control.cem import CEMConfig
from tactile_studio.control.centroid import CentroidConfig, CentroidController
from tactile_studio.control.episode import RunConfig, run_episode
from tactile_studio.control.mpc import MPCConfig, TactileMPC
from tactile_studio.rig import open_rig
from tests.fakes import FakeSimRig
from tests.fakes.predictors import ShiftPredictor


def frame(col, row=24, size=(48, 64)):
    img = np.full((*size, 3), 90, np.uint8)
    img[row - 3:row + 4, col - 3:col + 4] = 220
    return img


def predicted_from(mpc: TactileMPC, context_frames: list[np.ndarray], past_mm: list, plan_mm: np.ndarray):
    """The predictor's frames for ``plan_mm`` (H, 3) from a context of real frames (model-size uint8)."""
    ctx = torch.from_numpy(np.stack([f.transpose(2, 0, 1) for f in context_frames])[None].astype(np.float32) / 255)
    past = torch.tensor(np.asarray(past_mm, dtype=np.float32).reshape(1, -1, 3))
    with torch.no_grad():
        state = mpc.predictor.encode_context(ctx, past)
        out = mpc.predictor.rollout(state, torch.from_numpy(plan_mm[None].astype(np.float32)))[0]
    return (out.clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)


def test_the_step_after_planning_ahead_is_decided_on_the_real_frame():
    mpc = TactileMPC(ShiftPredictor(), MPCConfig(cem=CEMConfig(samples=60)), rng=np.random.default_rng(0))
    mpc.reset(frame(44))
    mpc.act(Observation(frame=frame(32), step=0))
    mpc.plan_ahead(np.array([2.0, 0.0, 0.0]), threading.Event())  # it finishes: nothing arrives meanwhile
    # The model expects the contact 1 mm to the left after +2 mm (2 px at 48x64: column 30);
    # the real frame shows it at column 38: the ball went elsewhere than predicted.
    real = frame(38)
    step = mpc.act(Observation(frame=real, executed_mm=np.array([2.0, 0.0, 0.0]), step=1))
    assert step.info["pipelined"] and step.info["ahead_iterations"] == 3
    # The answer's predictions are rolled out from the real frame, not from the predicted one.
    expected = predicted_from(mpc, [frame(32), real], [[2.0, 0.0, 0.0]], step.plan_mm)
    np.testing.assert_array_equal(step.predicted, expected)
    assumed = predicted_from(mpc, [frame(32), frame(30)], [[2.0, 0.0, 0.0]], step.plan_mm)
    assert np.abs(step.predicted.astype(int) - assumed).max() > 50
    # The plan is scored against the goal from there: its cost is the real context's.
    assert step.cost == pytest.approx(float(mpc._costs(*_real_state(mpc, step))[0][0]), rel=1e-5)


def _real_state(mpc, step):
    ctx, past = mpc.context()
    with torch.no_grad():
        state = mpc.predictor.encode_context(ctx, past)
    blocks = step.plan_mm[:: mpc.config.action_repeat] / mpc.std_mm
    return state, torch.from_numpy(blocks[None].astype(np.float32))


def test_planning_ahead_spends_only_what_is_left_of_the_budget_on_the_real_frame():
    predictor = ShiftPredictor()
    cfg = MPCConfig(cem=CEMConfig(samples=50, iterations=3), refine_steps=4)
    mpc = TactileMPC(predictor, cfg, rng=np.random.default_rng(1))
    mpc.reset(frame(44))
    mpc.act(Observation(frame=frame(32), step=0))
    arrived = threading.Event()
    calls = {"n": 0}
    real_rollout = predictor.rollout

    def rollout(state, actions):  # the real frame arrives during the second CEM iteration
        calls["n"] += 1
        if calls["n"] == 1 + 2 + 1:  # the predicted frame, iteration 1's two slices, one slice of iteration 2
            arrived.set()
        return real_rollout(state, actions)

    predictor.rollout = rollout
    mpc.plan_ahead(np.array([1.0, 0.0, 0.0]), arrived)
    assert calls["n"] == 4  # it stopped at the next slice
    predictor.rollout = real_rollout
    before = predictor.rollout_calls
    step = mpc.act(Observation(frame=frame(34), executed_mm=np.array([1.0, 0.0, 0.0]), step=1))
    assert step.info["ahead_iterations"] == 1 and step.info["ahead_refined"] == 0
    # On the real frame: the re-scored plans (1), the two CEM iterations left (2), and the
    # 4 refinement steps plus the final evaluation (5): the budget of a plan made after the frame.
    assert predictor.rollout_calls - before == 1 + 2 + 5
    assert step.info["evaluations"] == 3 * 50 + cfg.cem.elites + 1


class SlowStage:
    """Wraps a stage so that every move takes ``seconds`` of wall-clock time, as a real stage's does."""

    def __init__(self, stage, seconds, log):
        self._stage, self.seconds, self.log = stage, seconds, log

    def __getattr__(self, name):
        return getattr(self._stage, name)

    def move_to(self, x, y, z):
        self._stage.move_to(x, y, z)
        time.sleep(self.seconds)
        self.log.append(("moved", time.perf_counter()))


class PacedRig(FakeSimRig):
    """A fake hardware rig whose moves take wall-clock time; the sensor's reads are logged."""

    def __init__(self, seconds):
        super().__init__("ball")
        self.log = []
        self.stage = SlowStage(self.stage, seconds, self.log)
        read = self.sensor.read

        def logged_read():
            image = read()
            self.log.append(("read", time.perf_counter()))
            return image

        self.sensor.read = logged_read

    @property
    def moves_take_time(self) -> bool:
        return True

    @property
    def is_simulated(self) -> bool:  # as hardware: no reset, no truth
        return False

    def ground_truth(self):
        return None


def test_a_run_on_a_paced_stage_plans_ahead_and_stops_for_each_real_frame(monkeypatch):
    from tactile_studio.control import episode

    rig = PacedRig(seconds=0.25)
    predictor = ShiftPredictor()
    started = []  # (the thread, when a rollout began)
    real_rollout = predictor.rollout

    def rollout(state, actions):
        started.append((threading.current_thread(), time.perf_counter()))
        time.sleep(0.03)  # a slice of plans takes time: a whole plan (13 slices) outlasts the move
        return real_rollout(state, actions)

    arrivals = []  # when each worker was told its frame had arrived (the guard reads frames mid-move too)
    leave = episode._PlanningAhead.__exit__

    def noted_exit(self, *exc):
        if self._worker is not None:
            arrivals.append(time.perf_counter())
        return leave(self, *exc)

    monkeypatch.setattr(episode._PlanningAhead, "__exit__", noted_exit)
    predictor.rollout = rollout
    mpc = TactileMPC(predictor, MPCConfig(cem=CEMConfig(samples=100)), rng=np.random.default_rng(0))
    answers = []
    record = run_episode(rig, mpc, rig.sensor.read(), config=RunConfig(steps=6), rng=np.random.default_rng(0),
                         progress=lambda step, answer, before: answers.append(answer))
    assert record.info["pipelined"] and record.steps == 6
    workers = {}
    for thread, t in started:
        if thread.name == "plan-ahead":
            workers.setdefault(thread, []).append(t)
    assert len(workers) == len(arrivals) == 5  # one per move after the first step's
    for times, arrived in zip(workers.values(), arrivals, strict=True):
        assert times[0] < arrived
        # after its frame arrived, planning ahead starts at most the one slice it had already decided on
        assert len([t for t in times if t > arrived]) <= 1
    # The later steps were corrected from the real frame, none with a whole plan made ahead (a
    # step whose move was too short for one CEM iteration is planned from the real frame alone).
    corrected = [a for a in answers[1:] if a.info.get("pipelined")]
    assert len(corrected) >= 3 and all(a.info["ahead_iterations"] < 3 for a in corrected)
    moved = record.arrays["move_s"][1:]
    assert np.all(moved >= 0.25) and np.all(record.arrays["step_s"] >= record.arrays["move_s"])


def test_where_moves_are_instant_or_the_controller_cannot_plan_ahead_runs_are_sequential():
    with open_rig("sim:ball", seed=0) as rig:
        assert not rig.moves_take_time
        mpc = TactileMPC(ShiftPredictor(), MPCConfig(cem=CEMConfig(samples=20)), rng=np.random.default_rng(0))
        record = run_episode(rig, mpc, rig.sensor.read(), config=RunConfig(steps=2), rng=np.random.default_rng(0))
        assert not record.info["pipelined"]
    rig = PacedRig(seconds=0.0)
    goal = rig.sensor.background()
    goal[20:40, 27:53] = 160  # a dent, to move toward
    record = run_episode(rig, CentroidController(CentroidConfig()), goal, config=RunConfig(steps=2),
                         rng=np.random.default_rng(0))
    assert not record.info["pipelined"]


def test_the_mpc_command_plans_ahead_on_request(tmp_path):
    import json

    import cv2

    from tactile_studio.cli import main

    goal = tmp_path / "goal.png"
    cv2.imwrite(str(goal), np.full((48, 64, 3), 90, np.uint8))
    argv = ["mpc", "--rig", "sim:ball", "--goal", str(goal), "--steps", "3", "--samples", "20", "--iterations", "2"]
    for mode, expected in (("on", True), ("auto", False), ("off", False)):  # auto: the simulator moves in ms
        out = tmp_path / mode
        assert main([*argv, "--plan-ahead", mode, "--out", str(out)]) == 0
        assert json.loads((out / "run.json").read_text())["info"]["pipelined"] is expected
