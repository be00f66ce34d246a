"""The oracle: tactile MPC that plans with the simulator itself, leaving the real rig untouched."""

import numpy as np
import pytest

from tactile_studio.control import Observation
from tactile_studio.control.mpc import MPCConfig
from tactile_studio.control.oracle import oracle_controller
from tactile_studio.errors import ConfigError
from tactile_studio.rig import open_rig
from tactile_studio.rig.images import to_model_image
from tests.fakes import FakeSimRig

SMALL = MPCConfig().overridden(cem={"samples": 8, "iterations": 1, "elites": 4})


def pressed(spec="sim:ball:ideal", seed=0):
    rig = open_rig(spec, seed=seed)
    rig.press(0.6)
    return rig


def test_the_oracle_predicts_what_the_real_physics_then_does():
    with pressed() as rig:
        goal = rig.sensor.read()
        rig.stage.move_by(-2.0, 1.5, 0.0)
        oracle = oracle_controller(rig, SMALL, rng=np.random.default_rng(0))
        oracle.reset(goal, rig.sensor.background())
        answer = oracle.act(Observation(frame=rig.sensor.read(), step=1))  # step 1: no zero first action
        assert oracle.name == "oracle" and answer.plan_mm.shape == (15, 3)
        assert oracle.predictor.rollouts == 8  # one CEM iteration of 8 samples, each played out on the twin
        rig.stage.move_by(*answer.plan_mm[0])  # what the plan's first step does on the real rig
        real = to_model_image(rig.sensor.read()).astype(float) / 255
        predicted = answer.predicted[0].astype(float) / 255
        before = to_model_image(goal).astype(float) / 255
        err = np.mean((real - predicted) ** 2)
        assert err < 2e-5, f"the oracle's first predicted frame is off by MSE {err:.2e}"
        assert np.mean((before - real) ** 2) > 10 * err  # ... far closer than the frames differ anyway


def test_planning_leaves_the_real_rig_as_it_was():
    with pressed(seed=3) as planned, pressed(seed=3) as untouched:
        goal = planned.sensor.read()
        untouched.sensor.read()  # the same reads on both: the noise sequences stay in step
        for rig in (planned, untouched):
            rig.stage.move_by(1.0, -1.0, 0.0)
        oracle = oracle_controller(planned, SMALL, rng=np.random.default_rng(1))
        oracle.reset(goal, planned.sensor.background())
        oracle.act(Observation(frame=planned.sensor.read(), step=1))
        untouched.sensor.read()
        for rig in (planned, untouched):
            rig.stage.move_by(0.5, 0.5, 0.0)
        np.testing.assert_array_equal(planned.sensor.read(), untouched.sensor.read())
        np.testing.assert_array_equal(planned.world.data.qpos, untouched.world.data.qpos)


def test_the_oracle_needs_a_simulated_rig_and_no_refinement():
    with pytest.raises(ConfigError, match="needs a simulated rig"):
        oracle_controller(FakeSimRig("ball"), SMALL, rng=np.random.default_rng(0))
    with pressed() as rig, pytest.raises(ConfigError, match="not differentiable"):
        oracle_controller(rig, SMALL.overridden(refine_steps=5), rng=np.random.default_rng(0))
