"""The public rig API: specs, limits, stop/unlock, and what a bad input is told."""

import math

import numpy as np
import pytest

import tactile_studio.rig as rig_api
from tactile_studio.errors import ConfigError, RigSpecError, StageAlarmError, StageLimitError
from tactile_studio.rig import SIM_SPECS, Limits, Stage, TactileSensor, open_rig
from tactile_studio.rig.contact import guarded_stage


def test_public_names_are_importable():
    for name in ("open_rig", "Rig", "Stage", "TactileSensor", "Limits", "GroundTruth", "to_model_image"):
        assert hasattr(rig_api, name), name


@pytest.mark.parametrize("spec", SIM_SPECS)
def test_every_sim_spec_opens_and_follows_the_protocols(spec):
    with open_rig(spec, seed=0) as rig:
        assert isinstance(rig.stage, Stage)
        assert isinstance(rig.sensor, TactileSensor)
        frame = rig.sensor.read()
        assert frame.dtype == np.uint8 and frame.shape == (240, 320, 3)
        assert rig.sensor.background().shape == frame.shape
        assert rig.stage.limits.contains(rig.stage.position_mm)
        assert rig.is_simulated and rig.task == spec.split(":")[1]


def test_unknown_spec_lists_the_valid_ones():
    with pytest.raises(RigSpecError) as err:
        open_rig("sim:marble")
    for spec in SIM_SPECS:
        assert spec in str(err.value)


@pytest.fixture
def ball_rig():
    with open_rig("sim:ball", seed=0) as rig:
        yield rig


@pytest.mark.parametrize("move", [(0.0, 0.0, 100.0), (-40.0, 0.0, 0.0), (0.0, 30.0, 0.0)])
def test_moves_outside_the_limits_are_refused_and_nothing_moves(ball_rig, move):
    before = ball_rig.stage.position_mm.copy()
    with pytest.raises(StageLimitError, match="outside the travel limits"):
        ball_rig.stage.move_by(*move)
    assert np.allclose(ball_rig.stage.position_mm, before)
    limits = ball_rig.stage.limits
    with pytest.raises(StageLimitError):
        ball_rig.stage.move_to(limits.x_mm[1] + 0.1, 0.0, limits.z_mm[1])
    assert np.allclose(ball_rig.stage.position_mm, before)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_moves_are_refused(ball_rig, bad):
    before = ball_rig.stage.position_mm.copy()
    with pytest.raises(StageLimitError, match="finite"):
        ball_rig.stage.move_by(0.0, bad, 0.0)
    with pytest.raises(StageLimitError, match="finite"):
        ball_rig.stage.move_to(bad, 0.0, 10.0)
    assert np.allclose(ball_rig.stage.position_mm, before)


@pytest.mark.parametrize("bad, shown", [(("1", 0, 0), "x is '1' (str)"), ((0, True, 0), "y is True (bool)"),
                                        ((0, 0, np.bool_(False)), "z is np.False_ (bool)"),
                                        ((None, 0, 0), "x is None (NoneType)")])
def test_strings_and_bools_are_not_move_distances(ball_rig, bad, shown):
    before = ball_rig.stage.position_mm.copy()
    guarded = guarded_stage(ball_rig)
    for move in (ball_rig.stage.move_by, guarded.move_by, ball_rig.stage.move_to, guarded.move_to):
        with pytest.raises(StageLimitError, match="three numbers") as info:
            move(*bad)
        assert shown in str(info.value) and "int or float, not bool or str" in str(info.value)
    assert np.allclose(ball_rig.stage.position_mm, before)


@pytest.mark.parametrize("bad, shown", [("1.0", "got the string '1.0'"), ((1.0, 2.0), "got 2 values"),
                                        (np.array([1, 0, 0], dtype=bool), "array of bool"), (5.0, "got 5.0 (float)")])
def test_a_move_must_be_three_numbers(bad, shown):
    box = Limits(x_mm=(-10, 10), y_mm=(-10, 10), z_mm=(-10, 10))
    with pytest.raises(StageLimitError, match="three numbers") as info:
        box.target_for((0, 0, 0), bad)
    assert shown in str(info.value)


def test_numpy_numbers_are_move_distances(ball_rig):
    here = ball_rig.stage.position_mm
    ball_rig.stage.move_by(np.float32(1.0), np.int64(-1), 0.5)
    ball_rig.stage.move_to(*np.array([here[0], here[1], here[2] + 1.0], dtype=np.float32))
    assert np.allclose(ball_rig.stage.position_mm, here + [0, 0, 1.0], atol=0.02)


def test_moves_land_where_commanded(ball_rig):
    ball_rig.stage.move_by(2.0, -1.0, 3.0)
    assert np.allclose(ball_rig.stage.position_mm, np.array([2.0, -1.0, 11.5]), atol=0.02)
    ball_rig.stage.move_to(-3.0, 4.0, 12.0)
    assert np.allclose(ball_rig.stage.position_mm, [-3.0, 4.0, 12.0], atol=0.02)


def test_stop_locks_the_stage_until_unlocked(ball_rig):
    ball_rig.stage.stop()
    assert ball_rig.stage.state == "locked"
    with pytest.raises(StageAlarmError, match="unlock"):
        ball_rig.stage.move_by(1.0, 0.0, 0.0)
    ball_rig.stage.unlock()
    ball_rig.stage.move_by(1.0, 0.0, 0.0)
    assert ball_rig.stage.state == "idle"


def test_stop_from_another_thread_halts_a_move(ball_rig):
    import threading

    stage = ball_rig.stage
    world = ball_rig.world
    world.config.realtime = True  # the move takes wall time, so there is time to stop it
    errors = []

    def long_move():
        try:
            stage.move_by(12.0, 0.0, 0.0)
        except StageAlarmError as exc:
            errors.append(exc)

    thread = threading.Thread(target=long_move)
    thread.start()
    import time

    time.sleep(0.15)
    stage.stop()
    thread.join(timeout=5.0)
    assert not thread.is_alive()
    assert errors, "the stopped move should raise StageAlarmError"
    assert stage.position_mm[0] < 11.0  # it did not finish the 12 mm move
    assert stage.state == "locked"


def test_limits_validate_their_fields():
    with pytest.raises(ConfigError, match="x_mm"):
        Limits(x_mm=(5.0, -5.0), y_mm=(0.0, 1.0), z_mm=(0.0, 1.0))
    with pytest.raises(ConfigError, match="z_mm"):
        Limits(x_mm=(0.0, 1.0), y_mm=(0.0, 1.0), z_mm=(0.0, math.nan))
    box = Limits(x_mm=(-1, 1), y_mm=(-1, 1), z_mm=(0, 2))
    assert box.contains((0, 0, 1)) and not box.contains((0, 0, 3))
    assert np.allclose(box.clip((5, -5, 1)), (1, -1, 1))
