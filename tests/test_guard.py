"""The contact guard on any Stage: in-memory fakes, and a GrblStage on the fake board."""

from __future__ import annotations

import numpy as np
import pytest

from tactile_studio.errors import ConfigError, ContactLimitError, StageLimitError
from tactile_studio.rig import Stage
from tactile_studio.rig.grbl import GrblConfig, GrblStage
from tactile_studio.rig.guard import GuardConfig, GuardedStage, deviation
from tests.fakes import ContactSensor, FakeStage
from tests.fakes.grbl_device import FakeGrbl


def guarded(start=(0.0, 0.0, 0.0), **cfg):
    stage = FakeStage(start=start)
    sensor = ContactSensor(stage, contact_z_mm=-2.0, gain=40.0)
    return GuardedStage(stage, sensor, GuardConfig(**{"max_deviation": 60.0, "step_mm": 0.25, **cfg})), stage


def test_deviation_measure():
    bg = np.full((60, 80, 3), 100, np.uint8)
    assert deviation(bg, bg) == 0.0
    dent = bg.copy()
    dent[20:30, 30:40, 1] = 180  # a small, deep dent in one channel still counts
    assert deviation(dent, bg) > 60.0
    with pytest.raises(ValueError):
        deviation(dent[:10], bg)


def test_pressing_down_stops_at_the_limit():
    guard, stage = guarded()
    assert isinstance(guard, Stage)
    with pytest.raises(ContactLimitError, match="deviation"):
        guard.move_by(0.0, 0.0, -10.0)
    z = stage.position_mm[2]
    # deviation reaches 60 at 1.5 mm past contact (z = -3.5); at most one sub-step beyond
    assert -3.75 - 1e-9 <= z <= -3.5 + 1e-9
    assert min(m[2] for m in stage.moves) == pytest.approx(z)
    steps = np.diff([0.0] + [m[2] for m in stage.moves])
    assert np.all(steps >= -0.25 - 1e-9)


def test_refuses_down_but_allows_up_and_sideways_when_pressed():
    guard, stage = guarded(start=(0.0, 0.0, -4.0))
    with pytest.raises(ContactLimitError):
        guard.move_by(0.0, 0.0, -0.1)
    assert stage.moves == []  # refused before moving
    guard.move_by(1.0, 0.0, 0.0)
    guard.move_by(0.0, 0.0, 3.0)
    np.testing.assert_allclose(stage.position_mm, [1, 0, -1])
    guard.move_to(0.0, 0.0, -2.5)  # back down, shallow enough
    assert stage.position_mm[2] == pytest.approx(-2.5)


def test_force_limit():
    stage = FakeStage()
    sensor = ContactSensor(stage, contact_z_mm=-2.0, gain=0.0)  # the image never changes
    force = lambda: 2.0 * sensor.depth_mm()  # noqa: E731 - 2 N per mm
    guard = GuardedStage(stage, sensor, GuardConfig(max_force_n=1.0, step_mm=0.1), force_n=force)
    with pytest.raises(ContactLimitError, match="force"):
        guard.move_to(0.0, 0.0, -5.0)
    assert -2.6 - 1e-9 <= stage.position_mm[2] <= -2.5 + 1e-9


def test_limits_are_checked_before_anything_moves():
    guard, stage = guarded()
    with pytest.raises(StageLimitError):
        guard.move_by(0.0, 0.0, -100.0)
    with pytest.raises(StageLimitError):
        guard.move_to(float("nan"), 0.0, 0.0)
    assert stage.moves == []


def test_passes_through_stop_unlock_close():
    guard, stage = guarded()
    guard.stop()
    assert guard.state == "locked"
    guard.unlock()
    guard.close()
    assert stage.closed and "contact guard" in guard.info()


def test_guard_on_a_grbl_stage(tmp_path):
    with FakeGrbl(tmp_path / "tty") as dev:
        cfg = GrblConfig(port=dev.port, boot_wait_s=0.0, poll_interval_s=0.02, feed_mm_min=6000.0)
        with GrblStage(cfg) as grbl:
            sensor = ContactSensor(grbl, contact_z_mm=-1.0, gain=100.0)
            guard = GuardedStage(grbl, sensor, GuardConfig(max_deviation=50.0, step_mm=0.2))
            guard.move_by(-3.0, 0.0, -0.8)  # not yet in contact: fine
            with pytest.raises(ContactLimitError):
                guard.move_by(0.0, 0.0, -5.0)
            z = grbl.position_mm[2]
            assert -1.7 - 1e-3 <= z <= -1.5 + 1e-3
            zs = [float(line.split(" Z")[1].split()[0]) for line in dev.lines if line.startswith("$J=G53")]
            assert len(zs) > 3 and np.all(np.diff(zs) >= -0.2 - 1e-3)  # small checked sub-steps


@pytest.mark.parametrize("bad", [dict(max_deviation=0), dict(step_mm=-1.0), dict(max_force_n=float("inf")),
                                 dict(percentile=0)])
def test_config_validation_names_the_field(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        GuardConfig(**bad)


def test_move_holding_depth_goes_sideways_when_pressing_is_refused():
    guard, stage = guarded()
    with pytest.raises(ContactLimitError):
        guard.move_by(0.0, 0.0, -10.0)
    z_limit = stage.position_mm[2]
    done = guard.move_to_holding_depth(2.0, 1.0, z_limit - 1.0)  # asks to press on and move sideways
    assert done[:2] == pytest.approx([2.0, 1.0])
    assert done[2] >= z_limit  # it held the depth instead of pressing
    assert stage.position_mm == pytest.approx(done)


def test_a_micron_downward_wobble_is_not_a_press():
    guard, stage = guarded()
    with pytest.raises(ContactLimitError):
        guard.move_by(0.0, 0.0, -10.0)
    here = stage.position_mm.copy()
    guard.move_to(here[0] + 1.0, here[1], here[2] - 0.005)  # the read-back position wobbled
    assert stage.position_mm[0] == pytest.approx(here[0] + 1.0)
