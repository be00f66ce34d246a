"""The contact guard on any Stage: in-memory fakes, a GrblStage on the fake board, and the simulated rig
(collection and controller runs through it)."""

from __future__ import annotations

import numpy as np
import pytest

from tactile_studio.control import ControlStep, Observation
from tactile_studio.control.episode import RunConfig, run_episode
from tactile_studio.data.collect import CollectConfig, collect
from tactile_studio.data.episodes import EpisodeStore
from tactile_studio.errors import ConfigError, ContactLimitError, StageLimitError
from tactile_studio.rig import Stage, open_rig
from tactile_studio.rig.contact import guarded_stage
from tactile_studio.rig.grbl import GrblConfig, GrblStage
from tactile_studio.rig.guard import GuardedStage
from tactile_studio.rig.guard_config import GuardConfig, deviation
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


def test_force_limit_stops_then_backs_off_under_the_limit():
    stage = FakeStage()
    sensor = ContactSensor(stage, contact_z_mm=-2.0, gain=0.0)  # the image never changes
    force = lambda: 2.0 * sensor.depth_mm()  # noqa: E731 - 2 N per mm
    guard = GuardedStage(stage, sensor, GuardConfig(max_force_n=1.0, step_mm=0.1), force_n=force)
    with pytest.raises(ContactLimitError, match="force .* reached the limit 1 N.*backed off"):
        guard.move_to(0.0, 0.0, -5.0)
    deepest = min(m[2] for m in stage.moves)
    assert -2.6 - 1e-9 <= deepest <= -2.5 + 1e-9  # 1 N at z = -2.5: at most one 0.1 mm sub-step beyond
    assert stage.position_mm[2] > deepest and force() < 0.75  # backed off: release_fraction 1/4 under
    assert guard.force_stops == 1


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
                                 dict(percentile=0), dict(gel_stiffness_n_per_mm=0.0),
                                 dict(force_step_fraction=1.5), dict(release_fraction=True)])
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


# ---------------------------------------------------------------------- the force limit on every path
class SurfaceForce:
    """A load cell over a surface whose height varies with x (a die tipping under a drag):
    ``stiffness`` N/mm of gel compression where the surface is above the stage's z."""

    def __init__(self, stage, height_mm, stiffness=2.0):
        self.stage, self.height_mm, self.stiffness = stage, height_mm, stiffness

    def at(self, point) -> float:
        x, _, z = point
        return self.stiffness * max(0.0, self.height_mm(x) - z)

    def __call__(self) -> float:
        return self.at(self.stage.position_mm)


def bump(x):  # rises to 0.8 mm at x = 3 and falls again: a die rocking over an edge
    return 0.8 * max(0.0, 1.0 - abs(x - 3.0))


def force_guard(height_mm, **cfg):
    stage = FakeStage()
    force = SurfaceForce(stage, height_mm)
    config = GuardConfig(max_force_n=1.0, gel_stiffness_n_per_mm=2.0, **cfg)
    return GuardedStage(stage, ContactSensor(stage, gain=0.0), config, force_n=force), stage, force


def test_the_sub_step_is_derived_from_the_gel_stiffness():
    sim = GuardConfig(max_force_n=6.0, gel_stiffness_n_per_mm=3.3)
    assert sim.substep_mm == pytest.approx(0.25 * 6.0 / 3.3)  # a quarter of the limit per sub-step
    assert sim.substep_mm * 3.3 <= 6.0 / 4 + 1e-9
    assert GuardConfig(max_force_n=6.0, gel_stiffness_n_per_mm=3.3, step_mm=0.2).substep_mm == 0.2  # the smaller
    assert GuardConfig(max_force_n=6.0).substep_mm == 0.25  # stiffness unknown: the default
    assert GuardConfig().substep_mm == 0.25


def test_sideways_moves_are_checked_where_a_force_is_known():
    guard, stage, force = force_guard(bump)
    with pytest.raises(ContactLimitError, match="force"):
        guard.move_to(6.0, 0.0, 0.0)  # straight through the bump at z = 0 would be 1.6 N
    seen = [force.at(m) for m in stage.moves]
    # one sub-step (0.125 mm here) adds at most a quarter of the limit
    assert max(seen) <= 1.0 * 1.25 + 1e-9
    assert 1.0 <= max(seen) and force() < 0.75  # it reached the limit, then backed off
    x_stop = stage.position_mm[0]
    assert 2.3 < x_stop < 3.0 and stage.moves[-1][0] == x_stop  # stopped on the rise; the back-off is straight up


def test_holding_depth_carries_on_sideways_at_the_relieved_height():
    guard, stage, force = force_guard(bump)
    done = guard.move_to_holding_depth(6.0, 0.0, 0.0)
    np.testing.assert_allclose(done[:2], [6.0, 0.0])
    np.testing.assert_allclose(stage.position_mm, done)
    assert done[2] > 0.0  # carried on higher than asked
    assert max(force.at(m) for m in stage.moves) <= 1.25 + 1e-9 and guard.force_stops >= 1


def test_moves_held_short_are_counted_and_logged_without_flooding(monkeypatch, caplog):
    """A wall too steep to climb: each move keeps reaching the force limit and holds where the
    last try stopped. The guard counts them; the log says the first few in full, then the
    process's count at 10, 100, ... (a die collection held thousands short, one line each)."""
    from tactile_studio.rig import guard as guard_module

    monkeypatch.setattr(guard_module, "held_short_log", guard_module._HeldShortLog())
    guard, stage, force = force_guard(lambda x: 5.0 * max(0.0, x - 1.0))  # rises 5 mm per mm past x = 1
    with caplog.at_level("WARNING", logger="tactile_studio.rig.guard"):
        for _ in range(25):
            stage.move_to(0.0, 0.0, 0.5)  # back before the wall (the fake stage itself: nothing pressed there)
            done = guard.move_to_holding_depth(4.0, 0.0, 0.5)
            assert done[0] < 4.0 and force() <= 1.0  # held short, under the limit
    assert guard.held_short == 25 and guard_module.held_short_log.count == 25
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 5, lines  # three in full, that the rest are counted, and the count at 10
    assert all("kept reaching the limit" in line for line in lines[:3])
    assert lines[4].startswith("contact guard: 10 moves held short in this process so far")


def test_a_move_that_ends_over_the_limit_backs_off():
    guard, stage, force = force_guard(lambda x: 0.6)  # flat: 1 N at z = 0.1
    stage.move_to(0.0, 0.0, 1.0)
    with pytest.raises(ContactLimitError, match="force"):
        guard.move_to(0.0, 0.0, 0.05)  # the last sub-step (from 0.85 N) ends at 1.1 N
    assert stage.moves[-2][2] == pytest.approx(0.05)  # it arrived, the check on arrival caught it
    assert force() < 0.75


def test_moving_straight_up_is_never_blocked():
    guard, stage, force = force_guard(lambda x: 0.6, step_mm=0.1)
    stage.move_to(0.0, 0.0, -1.0)  # behind the guard's back: 3.2 N
    guard.move_to(0.0, 0.0, -0.5)  # straight up, through the limit zone
    assert stage.moves[-1][2] == -0.5 and len(stage.moves) == 2
    with pytest.raises(ContactLimitError):
        guard.move_by(1.0, 0.0, 0.0)  # sideways while over the limit: backs off first
    assert force() < 0.75 and stage.position_mm[0] == 0.0


def test_without_a_force_source_sideways_moves_are_single_moves():
    guard, stage = guarded(start=(0.0, 0.0, -4.0))
    guard.move_by(5.0, 0.0, 0.0)
    assert len(stage.moves) == 1


class WatchedFakeStage(FakeStage):
    """A FakeStage that can be halted mid-move, checking every ``every_mm``."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.watched_calls = 0

    def move_to_watched(self, x, y, z, *, stop_when, every_mm):
        self.watched_calls += 1
        start, target = self.position_mm, self.limits.check((x, y, z))
        n = max(1, int(np.ceil(np.linalg.norm(target - start) / every_mm)))
        for i in range(1, n + 1):
            self._pos = start + (target - start) * i / n
            if stop_when():
                return False
        self.moves.append(target)
        return True


def test_a_watched_stage_is_checked_during_one_move():
    stage = WatchedFakeStage()
    force = SurfaceForce(stage, bump)
    guard = GuardedStage(stage, ContactSensor(stage, gain=0.0),
                         GuardConfig(max_force_n=1.0, gel_stiffness_n_per_mm=2.0), force_n=force)
    done = guard.move_to_holding_depth(6.0, 0.0, 0.0)
    np.testing.assert_allclose(stage.position_mm, done)
    assert done[0] == 6.0 and guard.force_stops >= 1 and force() < 1.0
    assert stage.watched_calls >= 2  # the first move stopped on the bump, the rest went on higher


# ---------------------------------------------------------------------- on the simulated rig
def reading(rig, seen):
    def force_n():
        seen.append(rig.force_n())
        return seen[-1]

    return force_n


def sim_guard(rig, max_force_n, seen):
    base = guarded_stage(rig, max_force_n=max_force_n)
    return GuardedStage(base.stage, base.sensor, base.config, force_n=reading(rig, seen))


def test_guarded_stage_needs_only_the_rig():
    with open_rig("sim:ball:plate", seed=0) as rig:
        guard = guarded_stage(rig)
        assert isinstance(guard, Stage) and guard.config.max_force_n == 6.0
        assert guard.config.substep_mm == pytest.approx(0.25 * 6.0 / 3.3)  # from the plate's 3.3 N/mm spring
        assert "during moves" in guard.info()["contact guard"]
    with open_rig("sim:ball", seed=0) as rig:  # the bench level's yielding gel: its stiffest against the ball
        stiffness = rig.gel_stiffness_n_per_mm
        assert 3.3 < stiffness <= 50.0  # K over the ball's largest pressed area; at most the mount's
        assert guarded_stage(rig).config.substep_mm == pytest.approx(0.25 * 6.0 / stiffness)


def test_a_downward_jog_into_the_ball_stops_at_the_limit():
    seen = []
    with open_rig("sim:ball", seed=0) as rig:
        guard = sim_guard(rig, 4.0, seen)
        with pytest.raises(ContactLimitError, match="force"):
            guard.move_by(0.0, 0.0, -(guard.position_mm[2] - guard.limits.z_mm[0]))  # all the way down
        # checked every quarter of the limit's travel during the move: the stopping reading is
        # at most a quarter over the limit (the spring's force is exact and instantaneous)
        assert 4.0 <= max(seen) <= 4.0 * 1.25
        assert rig.force_n() < 4.0 * 0.75 and rig.world.gel_compression_mm() < 3.0


@pytest.mark.parametrize("direction_deg", [0, 90])
def test_a_sideways_drag_that_tips_the_die_stops_and_lifts(direction_deg):
    # Unguarded, this 6 mm drag of a die pressed to 2.9 N tips it onto an edge: 18 N (0 deg), 52 N (90 deg).
    seen = []
    with open_rig("sim:die:ideal", seed=0) as rig:  # on the bench's dice mat this drag slides the die instead
        rig.press(0.8)
        guard = sim_guard(rig, 6.0, seen)
        here = guard.position_mm
        a = np.radians(direction_deg)
        target = here + 6.0 * np.array([np.cos(a), np.sin(a), 0.0])
        with pytest.raises(ContactLimitError, match="force"):
            guard.move_to(*target)
        assert max(seen) <= 6.0 * 1.25 and rig.force_n() < 6.0 * 0.75
        assert guard.position_mm[2] > here[2] + 0.3  # lifted off the tipping die
        seen.clear()
        done = guard.move_to_holding_depth(*target)  # as collection does: carry on higher
        np.testing.assert_allclose(done[:2], target[:2])
        np.testing.assert_allclose(guard.position_mm, done, atol=0.05)
        assert max(seen) <= 6.0 * 1.25 and rig.force_n() < 6.0


def test_die_collection_never_records_more_than_the_limit(tmp_path):
    # Before the guard checked during moves, every die episode recorded 9.7-14 N.
    cfg = CollectConfig(episodes=3, seed=0)
    collect("sim:die:ideal", tmp_path, cfg)  # the level whose die tips hardest under a drag
    store = EpisodeStore(tmp_path)
    forces = np.concatenate([store.read(i).optional["force"] for i in store.indices()])
    # The force is recorded in the same physics state the guard last checked (< limit), so the
    # only tolerance is float32 rounding of the stored array.
    assert forces.max() <= cfg.max_force_n + 1e-5
    assert forces.max() > 0.75 * cfg.max_force_n  # the protocol does press the die hard


class Push:
    """A controller that keeps dragging sideways and pressing down."""

    name = "push"

    def reset(self, goal, background) -> None:
        pass

    def act(self, obs: Observation) -> ControlStep:
        return ControlStep(action_mm=np.array([6.0 if obs.step % 2 == 0 else -6.0, 3.0, -0.5]))


def test_controller_runs_hold_the_limit():
    with open_rig("sim:die", seed=0) as rig:
        goal = rig.sensor.background()
        record = run_episode(rig, Push(), goal, config=RunConfig(steps=6), rng=np.random.default_rng(0))
    assert record.arrays["force_n"].max() <= 6.0 + 1e-5
