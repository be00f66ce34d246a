"""Tactile MPC with the fake predictor: the pieces act() returns, and progress on sim:ball."""

import numpy as np
import pytest
import torch

from tactile_studio.control import Observation
from tactile_studio.control.cem import CEMConfig
from tactile_studio.control.episode import RigSession, RunConfig, run_episode
from tactile_studio.control.mpc import MPCConfig, TactileMPC, frame_weights
from tactile_studio.control.records import truth_dict
from tactile_studio.errors import ConfigError
from tactile_studio.rig import open_rig
from tests.fakes.predictors import ShiftPredictor


def frame(col, row=24, size=(48, 64)):
    img = np.full((*size, 3), 90, np.uint8)
    img[row - 3:row + 4, col - 3:col + 4] = 220
    return img


def test_act_returns_the_documented_pieces():
    predictor = ShiftPredictor()
    mpc = TactileMPC(predictor, MPCConfig(cem=CEMConfig(samples=40)), rng=np.random.default_rng(0))
    assert (mpc.horizon, mpc.blocks) == (15, 5)
    mpc.reset(frame(40), frame(32))
    first = mpc.act(Observation(frame=frame(32), step=0))
    np.testing.assert_array_equal(first.action_mm, 0.0)  # the authors' zero first action
    assert first.plan_mm is None and predictor.rollout_calls == 0
    step = mpc.act(Observation(frame=frame(32), executed_mm=np.zeros(3), step=1))
    assert step.action_mm.shape == (3,) and step.plan_mm.shape == (15, 3)
    assert step.predicted.shape == (15, 24, 32, 3) and step.predicted.dtype == np.uint8
    assert np.isfinite(step.cost) and step.replan_s > 0
    assert predictor.rollout_calls == 3  # one fused batch per CEM iteration, no extra rollout
    np.testing.assert_array_equal(step.plan_mm[0], step.plan_mm[2])  # blocks of action_repeat = 3
    assert np.all(np.abs(step.plan_mm) <= predictor.action_bounds_mm + 1e-6)
    assert step.action_mm[0] < 0  # contact must go right: the ball sensor moves left
    assert step.cost == pytest.approx(min(step.info["cem_costs"]))


def test_context_is_padded_until_c_frames_exist():
    mpc = TactileMPC(ShiftPredictor(task="die", context_frames=3), MPCConfig(zero_first_action=False,
                     cem=CEMConfig(samples=20)), rng=np.random.default_rng(0))
    assert mpc.horizon == 18
    mpc.reset(frame(40), frame(32))
    mpc.act(Observation(frame=frame(32), step=0))
    ctx, past = mpc.context()
    assert ctx.shape == (1, 3, 3, 48, 64) and past.shape == (1, 2, 3)
    mpc.act(Observation(frame=frame(30), executed_mm=np.array([1.0, 0, 0]), step=1))
    ctx, past = mpc.context()
    np.testing.assert_allclose(past[0].numpy(), [[0, 0, 0], [1, 0, 0]])
    assert not np.allclose(ctx[0, 1].numpy(), ctx[0, 2].numpy())


def test_weights_and_config_checks():
    np.testing.assert_array_equal(frame_weights(4, 10.0), [1, 1, 1, 10])
    with pytest.raises(ConfigError, match="multiple"):
        MPCConfig(horizon=10, action_repeat=3)
    with pytest.raises(ConfigError, match="refine_steps"):
        MPCConfig(refine_steps=-1)
    with pytest.raises(ConfigError, match="refine_lr"):
        MPCConfig(refine_lr=0)
    for bad in (-1e-3, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="action_penalty"):
            MPCConfig(action_penalty=bad)
    tuned = MPCConfig()
    assert tuned.overridden(cem={"samples": None}, warm_start=None) == tuned
    changed = tuned.overridden(cem={"samples": 17}, refine_steps=3)
    assert (changed.cem.samples, changed.refine_steps, changed.cem.init_std) == (17, 3, tuned.cem.init_std)
    with pytest.raises(ConfigError, match="reset"):
        TactileMPC(ShiftPredictor(), rng=np.random.default_rng(0)).act(Observation(frame=frame(30)))


def test_gradient_refinement_improves_on_a_weak_cem_plan():
    """A starved CEM (8 samples, 1 iteration) leaves a poor plan; Adam through the predictor
    lowers its cost, keeps it inside the bounds, and the returned frames are the plan's."""
    cem = CEMConfig(samples=8, elites=4, iterations=1)
    common = dict(zero_first_action=False, cem=cem)
    steps = {}
    for refine in (0, 30):
        predictor = ShiftPredictor()
        mpc = TactileMPC(predictor, MPCConfig(refine_steps=refine, refine_lr=0.1, **common),
                         rng=np.random.default_rng(0))
        mpc.reset(frame(44))
        steps[refine] = (mpc, mpc.act(Observation(frame=frame(32), step=0)))
    (plain, cem_only), (refined_mpc, refined) = steps[0], steps[30]
    assert (plain.name, refined_mpc.name) == ("mpc", "mpc_plus")  # refinement is not in the paper
    assert refined.info["cem_cost"] == pytest.approx(cem_only.cost)  # the same CEM draw
    assert refined.cost < 0.8 * cem_only.cost
    assert np.all(np.abs(refined.plan_mm) <= refined_mpc.bounds_mm + 1e-5)
    # the frames shown are the returned plan's prediction
    replay = refined_mpc.predictor.rollout(refined_mpc.predictor.encode_context(*refined_mpc.context()),
                                           torch.from_numpy(refined.plan_mm[None].astype(np.float32)))
    expect = (replay[0].clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)
    assert np.abs(expect.astype(int) - refined.predicted.astype(int)).max() <= 1


def test_effort_penalty_keeps_mpc_still_at_the_goal():
    """Where the pixel cost is flat (here: no contact in the goal or the frame, so every plan
    predicts the same image), CEM's plan without the penalty is whatever it drew; the effort
    penalty makes it prefer small moves, and the returned cost includes it."""
    blank = np.full((48, 64, 3), 90, np.uint8)
    plans = {}
    for penalty in (0.0, 1e-2):
        mpc = TactileMPC(ShiftPredictor(), MPCConfig(action_penalty=penalty, zero_first_action=False),
                         rng=np.random.default_rng(3))
        mpc.reset(blank)
        step = mpc.act(Observation(frame=blank, step=0))
        plans[penalty] = step.plan_mm
        with torch.no_grad():
            state = mpc.predictor.encode_context(*mpc.context())
            normalised = torch.from_numpy((step.plan_mm[::3] / mpc.std_mm)[None].astype(np.float32))
            cost, _ = mpc._costs(state, normalised)
        assert float(cost[0]) == pytest.approx(step.cost, rel=1e-4)
    effort = {k: float(np.sum((v / ShiftPredictor().action_std_mm) ** 2)) for k, v in plans.items()}
    assert effort[1e-2] < 0.5 * effort[0.0]
    assert np.abs(plans[1e-2][0]).max() < np.abs(plans[0.0][0]).max()


class BiasedShiftPredictor(ShiftPredictor):
    """A model with a static error: it predicts as if the sensor had already moved 1 mm further in +x."""

    def rollout(self, state, actions):
        bias = torch.zeros_like(actions)
        bias[:, 0, 0] = 1.0
        return super().rollout(state, actions + bias)


def test_offset_correction_stops_mpc_planning_away_a_static_model_error():
    """At the goal, a biased model makes the paper's cost plan a ~1 mm move that undoes the
    model's own error; with the offset correction the plan stays near zero."""
    travel = {}
    for correct in (False, True):
        travel[correct] = []
        for seed in range(3):
            mpc = TactileMPC(BiasedShiftPredictor(), MPCConfig(offset_correction=correct, action_penalty=1e-3,
                                                               zero_first_action=False), rng=np.random.default_rng(seed))
            mpc.reset(frame(32))
            travel[correct].append(mpc.act(Observation(frame=frame(32), step=0)).plan_mm[:, 0].sum())
    assert max(travel[False]) < -0.8  # the uncorrected plan moves -x to cancel the model's +1 mm
    assert max(abs(t) for t in travel[True]) < 0.5


def test_refinement_leaves_the_model_weights_alone():
    model = pytest.importorskip("tactile_studio.model.predictor")
    net = model.TactilePredictor(model.config_for("tiny"), action_std_mm=(3.5, 3.5, 0.3), task="ball").eval()
    before = [p.detach().clone() for p in net.parameters()]
    mpc = TactileMPC(net, MPCConfig(cem=CEMConfig(samples=8, elites=4), refine_steps=3, zero_first_action=False),
                     rng=np.random.default_rng(0))
    mpc.reset(frame(40))
    step = mpc.act(Observation(frame=frame(32), step=0))
    assert step.cost <= step.info["cem_cost"] + 1e-9
    for old, new in zip(before, net.parameters(), strict=True):
        assert new.grad is None and torch.equal(old, new.detach())


@pytest.mark.parametrize("warm_start", [False, True])
def test_mpc_moves_the_ball_toward_a_nearby_goal(warm_start):
    cfg = RunConfig(steps=6)
    with open_rig("sim:ball", seed=0) as rig:
        session = RigSession(rig, cfg)
        session.start(np.random.default_rng(4))  # the run starts where the goal's moves began
        session.move([3.0, -2.0, 0.0])
        goal, goal_truth = rig.sensor.read(), truth_dict(rig.ground_truth())
        session.lift()
        predictor = ShiftPredictor(background=rig.sensor.background())
        mpc = TactileMPC(predictor, MPCConfig(warm_start=warm_start), rng=np.random.default_rng(1))
        record = run_episode(rig, mpc, goal, config=cfg, rng=np.random.default_rng(4), goal_truth=goal_truth)
    dist = np.linalg.norm(record.arrays["truth_centroid_mm"] - np.array(goal_truth["centroid_mm"]), axis=1)
    assert dist[-1] < 0.6 * dist[0]
    assert record.arrays["predictions"].shape == (6, 15, 24, 32, 3)
    assert record.arrays["planned"].tolist() == [False] + [True] * 5


def test_the_real_predictor_class_plugs_in():
    """An untrained tactile_studio.model predictor: shapes and the interface, not quality."""
    model = pytest.importorskip("tactile_studio.model.predictor")
    torch = pytest.importorskip("torch")
    net = model.TactilePredictor(model.config_for("tiny"), action_std_mm=(3.5, 3.5, 0.3), task="ball").eval()
    mpc = TactileMPC(net, MPCConfig(cem=CEMConfig(samples=16), zero_first_action=False),
                     rng=np.random.default_rng(0))
    mpc.reset(frame(40), frame(32))
    with torch.no_grad():
        step = mpc.act(Observation(frame=frame(32), step=0))
    assert step.plan_mm.shape == (15, 3) and step.predicted.shape == (15, *net.model_size, 3)
    assert np.all(np.abs(step.action_mm) <= net.action_bounds_mm + 1e-6)


def test_the_mpc_command_refuses_a_model_of_another_task(tmp_path, capsys):
    import cv2

    from tactile_studio.cli import main

    goal = tmp_path / "goal.png"
    cv2.imwrite(str(goal), np.full((48, 64, 3), 90, np.uint8))
    argv = ["mpc", "--rig", "sim:ball", "--goal", str(goal), "--steps", "1", "--samples", "20", "--iterations", "1"]
    assert main([*argv, "--model", "die", "--out", str(tmp_path / "die")]) == 2
    err = capsys.readouterr().err
    assert "the bundled 'die' model was trained on the die task; this rig's task is ball: use --model ball" in err
    assert not (tmp_path / "die").exists()
    assert main([*argv, "--model", "ball", "--out", str(tmp_path / "ball")]) == 0  # the rig's own task runs
    assert (tmp_path / "ball").is_dir()
