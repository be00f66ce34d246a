"""The bench level's effects, each through the public rig API and ``ground_truth()``.

Every figure asserted here follows from the parameters' physical sources in
``tactile_studio/rig/sim/bench.py`` (nothing there was tuned to these tests).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tactile_studio.rig.sim.bench import BenchEffects, GelBench
from tactile_studio.rig.sim.gel_bench import GelSurface
from tactile_studio.rig.sim.rig import open_sim_rig


def bench_rig(task: str, *effects: str, seed: int = 0, **parts):
    """``task`` on the bench level with only ``effects`` on (all when none are named)."""
    chosen = BenchEffects(**parts)
    if effects:
        chosen = replace(chosen, enabled=frozenset(effects))
    return open_sim_rig(task, level="bench", seed=seed, effects=chosen)


def cap_offset_mm(rig) -> np.ndarray:
    """Where the stick's cap top is relative to the gel's centre (x, y), mm."""
    return rig.ground_truth().object_pos_mm[:2] - rig.world.carriage_mm()[:2]


# -- stick ---------------------------------------------------------------------------------------
def test_a_slide_in_contact_drags_the_stick_and_only_a_lift_moves_the_imprint():
    with bench_rig("stick", "stick") as rig:
        rig.press(1.0)
        before, cap0 = rig.ground_truth(), cap_offset_mm(rig)
        rig.stage.move_by(4.0, 0.0, 0.0)  # slide the pressed gel 4 mm
        after = rig.ground_truth()
        tilt = float(after.stick_deflection_deg[1])
        assert tilt > 10.0, f"a 4 mm slide tilted the stick by only {tilt:.1f} deg"
        # the rubber cap is dragged along: its top stays under the same spot of the gel
        assert np.linalg.norm(cap_offset_mm(rig) - cap0) < 0.5
        # lift (the springs centre the stick), move back 8 mm, press again: the imprint moved by the move
        z = rig.stage.position_mm[2]
        rig.stage.move_to(rig.stage.position_mm[0] - 8.0, 0.0, z + 5.0)
        assert np.abs(rig.ground_truth().stick_deflection_deg).max() < 1.0
        rig.press(1.0)
        pressed = rig.ground_truth()
        assert np.abs(pressed.stick_deflection_deg).max() < 1.0  # pressed straight down, it stays upright
        moved = pressed.contact_centroid_mm - before.contact_centroid_mm
        np.testing.assert_allclose(moved, [4.0, 0.0], atol=0.3)  # the gel is 4 mm left of where it began


# -- ball ----------------------------------------------------------------------------------------
def test_a_fast_drag_rolls_the_ball_and_a_lift_loses_it_from_under_the_finger():
    """Rolling between the gel and the bowl asks for a tangential force of about m a / 3 (1.4 g
    at the stage's 500 mm/s^2: 0.2 mN), a thousandth of what steel on silicone (0.5) offers
    under a 2 N press, so even the fastest jog rolls the ball instead of slipping it (README:
    ball slip). What loses the ball on the bench is a lift: the bowl takes it back. On the plate:
    a ball sunk in the yielding gel's dimple is carried further than a roller between two flat
    surfaces (6.0 mm of this 10 mm drag; tests/test_yielding_gel.py measures that)."""
    with bench_rig("ball", gel=GelBench(yields=False)) as rig:
        rig.press(0.6)
        start, here = rig.ground_truth(), rig.stage.position_mm
        rig.stage.jog_watched(here[0], here[1] + 10.0, here[2], feed_mm_min=rig.stage.max_feed_mm_min,
                              stop_when=lambda: False)
        dragged = rig.ground_truth()
        rolled = dragged.object_pos_mm[:2] - start.object_pos_mm[:2]
        np.testing.assert_allclose(rolled, [0.0, 5.0], atol=0.3)  # half the drag: rolling, no slip
        np.testing.assert_allclose(dragged.contact_centroid_mm - start.contact_centroid_mm, [0.0, -5.0], atol=0.3)
        z = rig.stage.position_mm[2]
        rig.stage.move_by(0.0, 0.0, 3.0)  # lift: the bowl rolls the ball back toward its middle
        assert rig.ground_truth().contact_centroid_mm is None
        rig.world.settle(2.0)
        assert abs(rig.ground_truth().object_pos_mm[1]) < 2.0
        rig.stage.move_to(*rig.stage.position_mm[:2], z)  # the same press again
        found = rig.ground_truth().contact_centroid_mm
        assert found is not None and found[1] < -9.0, f"the ball is still under the finger at {found}"


# -- gel -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("level", ["bench", "ideal"])
def test_the_gel_relaxes_under_a_held_press_only_on_the_bench(level):
    effects = BenchEffects(enabled=frozenset({"gel"}))
    with open_sim_rig("ball", level=level, seed=0, effects=effects) as rig:
        rig.press(0.8)
        rig.world.settle(0.1)  # past the press's own transient (a ball in the yielding gel: 1.72 N, 0.1 s later 1.22)
        first = rig.force_n()
        rig.world.settle(1.5)
        ratio = rig.force_n() / first
    if level == "bench":
        relaxed = GelBench().relaxed_fraction
        assert 1.0 - relaxed - 0.05 < ratio < 0.9, ratio  # most of the relaxing part is gone after 3 tau
    else:
        assert ratio == pytest.approx(1.0, abs=0.02)


def test_loading_and_unloading_the_gel_differ_hysteresis():
    with bench_rig("ball", "gel") as rig:
        rig.press(0.2)
        here = rig.stage.position_mm.copy()
        rig.stage.move_to(here[0], here[1], here[2] - 0.6)
        rig.world.settle(1.0)  # held deep: the gel relaxes
        rig.stage.move_to(here[0], here[1], here[2] - 0.3)
        unloading = rig.force_n()
    with bench_rig("ball", "gel") as fresh:
        fresh.press(0.2)
        here = fresh.stage.position_mm.copy()
        fresh.stage.move_to(here[0], here[1], here[2] - 0.3)
        loading = fresh.force_n()
    assert unloading < 0.9 * loading, (loading, unloading)


def test_an_imprint_fades_after_the_object_has_left():
    with bench_rig("ball", "gel") as rig:
        rig.press(0.8)
        rig.world.settle(1.0)
        rig.sensor.read()
        here = rig.stage.position_mm
        rig.stage.move_to(here[0], here[1], here[2] + 3.0)  # lifted clear
        assert rig.ground_truth().max_indent_mm == 0.0
        background = rig.sensor.background().astype(float)
        left = [float(np.abs(rig.sensor.read().astype(float) - background).max())]
        for _ in range(4):
            rig.world.settle(0.5)
            left.append(float(np.abs(rig.sensor.read().astype(float) - background).max()))
    assert left[0] > 20.0, left  # still visible just after the lift (the noise alone: under 6)
    assert left == sorted(left, reverse=True) and left[-1] < left[0] / 2, left


def test_a_sideways_load_shears_the_imprint_before_anything_slips():
    gel = GelBench()
    surface = GelSurface(gel, (48, 64), 0.5)
    indent = np.zeros((48, 64), np.float32)
    indent[20:28, 28:36] = 0.5  # a 4 x 4 mm contact: 16 mm2
    centre = lambda img: float((img.sum(axis=0) * np.arange(64)).sum() / img.sum())  # noqa: E731
    still = centre(surface.surface(indent, 0.0, np.zeros(2)).copy())
    surface.reset()
    force = 0.4  # N along +x: u = F h / (G A) = 0.4 * 2 / (0.1 * 16) = 0.5 mm = 1 px
    dragged = centre(surface.surface(indent, 0.0, np.array([force, 0.0])).copy())
    assert dragged - still == pytest.approx(1.0, abs=0.1)
    surface.reset()
    far = centre(surface.surface(indent, 0.0, np.array([50.0, 0.0])).copy())
    assert far - still == pytest.approx(gel.max_shear_mm / 0.5, abs=0.1)  # capped: it slips beyond


# -- stage ---------------------------------------------------------------------------------------
def test_the_stage_reports_its_command_while_backlash_and_scatter_move_the_carriage():
    with bench_rig("ball", "stage") as rig:
        stage, world = rig.stage, rig.world
        errors = []
        for x_from in (4.0, 0.0, 4.0, 0.0, 4.0, 0.0):
            stage.move_to(x_from, 0.0, 10.0)
            stage.move_to(2.0, 0.0, 10.0)  # the same target, from either side
            assert stage.position_mm[0] == pytest.approx(2.0, abs=0.03)  # what the controller counts
            errors.append(float(world.carriage_mm()[0]) - 2.0)
    from_above, from_below = np.mean(errors[0::2]), np.mean(errors[1::2])
    # each approach stops short by half the play: from above it stays above, from below below
    assert from_above - from_below == pytest.approx(BenchEffects().stage.backlash_mm, abs=0.025), errors


# -- die -----------------------------------------------------------------------------------------
def test_the_die_weighs_as_resin_and_slides_on_the_mat_where_the_ideal_one_grips():
    slid = {}
    for level in ("bench", "ideal"):
        with open_sim_rig("die", level=level, seed=0, effects=BenchEffects(enabled=frozenset({"die"}))) as rig:
            world, task = rig.world, rig.world.task
            if level == "bench":
                assert float(world.model.body("die").mass[0]) * 1000.0 == pytest.approx(2.2, abs=0.1)  # 18 mm resin d20
            with world.lock:  # a sideways shove of the resting die, 50 mm/s: how far does it slide?
                world.data.qvel[task._vadr] = 0.05
            x0 = rig.ground_truth().object_pos_mm[0]
            world.settle(0.2)
            slid[level] = rig.ground_truth().object_pos_mm[0] - x0
    # a block would slide v^2 / (2 mu g) = 0.21 mm on mu 0.6; the d20 also rocks on its face's
    # corners (measured 0.13 mm); on the ideal level's grippier table (0.9, and no priority) 0.03 mm
    assert 0.05 < slid["bench"] < 0.05**2 / (2 * BenchEffects().die.table_friction * 9.81) * 1000.0 * 1.2, slid
    assert slid["ideal"] < slid["bench"] / 2, slid


# -- camera --------------------------------------------------------------------------------------
def test_two_frames_of_a_still_scene_differ_by_the_sensors_noise():
    with bench_rig("ball", "camera") as rig:
        a, b = (rig.sensor.read().astype(float) for _ in range(2))
    noise = (a - b)[60:180, 80:240].reshape(-1, 3).std(axis=0) / np.sqrt(2)
    expected = np.array(BenchEffects().camera.noise_std)
    assert np.all(noise > 0.5 * expected) and np.all(noise < 1.5 * expected), noise


def test_a_switched_on_sensor_drifts_and_its_start_up_background_grows_stale():
    camera = replace(BenchEffects().camera, max_on_time_s=0.0)  # switched on at the reset
    with bench_rig("ball", "camera", camera=camera) as rig:
        frames = lambda: np.mean([rig.sensor.read() for _ in range(6)], axis=0)  # noqa: E731  flicker averaged
        first = frames()
        background = rig.sensor.background().astype(float)
        rig.world.settle(600.0)  # ten simulated minutes, nothing touching
        later = frames()
    fall = (first - later).mean(axis=(0, 1))  # per channel, levels (the noise averages out)
    assert fall[0] > 1.5 and fall[0] > 2 * fall[1], fall  # the red LED fades most as it warms
    stale = lambda frame: float((background - frame)[..., 0].mean())  # noqa: E731  red below the background
    assert stale(later) > stale(first) + 1.5, (stale(first), stale(later))
