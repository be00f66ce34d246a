"""A gel that yields (issue 24, part 2), on the bench level, through the public API and
``ground_truth()``.

The plate level's gel (the bench level's until 2026-12-25) is a rigid plate on a spring: its
load has nothing to do with the imprint the optics draw, a pressed die meets a flat plate and a
ball a roller's two flat surfaces. The bench level's gel is an elastic foundation (K = 3 G / h)
carried by tiles (rig/sim/gel_bed.py). Run on the plate (``LEVEL = "plate"``) the load, die and
ball tests fail (load 0.29-2.8 x K times the imprint; the die tips in 4 of 8; the ball rolls
1.49 mm); the relaxation and stick tests pass there too: they hold what the plate already did
and the yielding gel must keep. All pass under tests/pins.py's float noise (seeds 0-3).
"""

import math

import numpy as np
import pytest

from tactile_studio.control.episode import RunConfig
from tactile_studio.rig import open_rig
from tactile_studio.rig.contact import guarded_stage, in_contact, press_to_contact
from tactile_studio.rig.sim.bench import GelBench

LEVEL = "bench"
K = GelBench().foundation_modulus_n_mm3  # N/mm^3: 3 x 0.1 MPa / 2 mm


def pressed(rig, task: str, depth_mm: float, seed=0):
    """Reset, find first contact through the guard, press ``depth_mm`` past it; the guarded
    stage and where it was sent."""
    cfg = RunConfig().for_task(task)
    rig.reset(np.random.default_rng(seed))
    stage = guarded_stage(rig, cfg)
    background = rig.sensor.background()
    z_contact = press_to_contact(stage, lambda: in_contact(rig, background, cfg), cfg)
    here = np.asarray(stage.position_mm, dtype=float)
    return stage, stage.move_to_holding_depth(here[0], here[1], z_contact - depth_mm)


def held_readings(rig, seconds: float, every_s: float = 0.02):
    """(load cell N, K x the imprint's integral N) sampled while the carriage holds still."""
    world, grid = rig.world, rig.sensor.grid
    loads, imprint = [], []
    for _ in range(int(seconds / every_s)):
        world.settle(every_s)
        loads.append(rig.force_n())
        imprint.append(K * float(rig.sensor.indentation_mm().sum()) * grid.mm_per_px**2)
    return np.array(loads), np.array(imprint)


@pytest.mark.parametrize("task", ["die", "ball", "stick"])
def test_the_load_is_the_foundation_under_the_imprint_the_optics_draw(task):
    """One height map: what the load cell reads is K times the integral of the indentation the
    sensor draws (medians over a 0.2 s hold, pressed 0.6 mm). The plate level reads
    3.3 N/mm of its own whatever the object's shape."""
    with open_rig(f"sim:{task}:{LEVEL}", seed=0) as rig:
        pressed(rig, task, 0.6)
        loads, imprint = held_readings(rig, 0.2)
        ratio = np.median(loads) / np.median(imprint)
        assert np.median(imprint) > 0.1, f"{task}: nothing pressed ({np.median(imprint):.3f} N)"
        # The load relaxes by up to the gel's relaxed fraction (30 %) under a held press; the
        # imprint, the object's shape, does not.
        low = 1.0 - GelBench().relaxed_fraction - 0.05
        assert low <= ratio <= 1.3, f"{task}: load {np.median(loads):.2f} N, K x imprint {np.median(imprint):.2f} N"


def test_a_held_press_relaxes_and_the_gel_recovers_after_a_lift():
    """Each tile is a standard linear solid (30 % relaxing over 0.5 s): a die held pressed loses
    about that share of its load within 1.5 s, and after a lift of 2 s a new press reads as the
    first did."""
    with open_rig(f"sim:die:{LEVEL}", seed=0) as rig:
        stage, at = pressed(rig, "die", 0.6)
        loads, _ = held_readings(rig, 1.5, every_s=0.05)
        first, last = np.median(loads[:3]), np.median(loads[-5:])
        assert 0.15 <= 1 - last / first <= 0.4, f"{first:.2f} N -> {last:.2f} N"
        stage.move_to(at[0], at[1], at[2] + 3.0)
        assert rig.force_n() < 0.02
        rig.world.settle(2.0)
        stage.move_to(*at)
        again, _ = held_readings(rig, 0.1, every_s=0.05)
        assert abs(np.median(again) - first) <= 0.2 * first, f"first press {first:.2f} N, again {np.median(again):.2f} N"


def test_a_dragged_die_tips_in_most_directions_under_the_force_limit():
    """Pressed 1 mm past first contact (as far as the 6 N limit lets it) and dragged 8 mm in
    1 mm moves: its edges sink in, it tilts and goes over. ``benchmarks/die_drag_tips.py
    --level bench --drag 8`` (the same resets): 6 of 8, peak 5.8 N; the two drags aimed at a
    vertex lift the die onto it and never tip. The plate: 4 of 8 here. The die's path
    parts at the first move under a rounding difference (tests/pins.py), so one direction's
    outcome may differ on another machine: the test asks for 5.

    Not met: the issue's 6 mm. Over 6 mm the die tips in 2 of 8 (the plate: 2): a top
    held perfectly reaches the tipping point (21 deg) only after 5.2 mm
    (benchmarks/die_tip_statics.py), and its friction's creep (it rolls 3.5 deg per mm of
    drag, against 4 for a perfect grip) takes the rest: at 6 mm it is at 21 deg, not over."""
    tips, peak = 0, 0.0
    with open_rig(f"sim:die:{LEVEL}", seed=0) as rig:
        for direction in range(0, 360, 45):
            before = rig.ground_truth().die_top_face
            stage, at = pressed(rig, "die", 1.0, seed=[0, direction])  # benchmarks/die_drag_tips.py's resets
            unit = np.array([math.cos(math.radians(direction)), math.sin(math.radians(direction)), 0.0])
            for _ in range(8):
                at = stage.move_to_holding_depth(*stage.limits.clip(np.asarray(at, dtype=float) + unit))
                peak = max(peak, rig.force_n())
            tips += rig.ground_truth().die_top_face != before
    assert tips >= 5, f"tipped in {tips} of 8"
    assert peak <= 6.0 + 0.3, f"peak force {peak:.2f} N"  # the guard's limit, and its 0.04 s of settling


def test_a_stick_cap_is_gripped_and_dragged():
    """Pressed 0.5 mm and dragged 2 mm, the cap goes with the gel: the stick leans by the drag
    over its lever (within a fifth), not by a slip's share of it."""
    with open_rig(f"sim:stick:{LEVEL}", seed=0) as rig:
        stage, at = pressed(rig, "stick", 0.5)
        lever_mm = rig.world.task.cap_top_mm
        start = rig.ground_truth().stick_deflection_deg.copy()
        for _ in range(4):
            at = stage.move_to_holding_depth(at[0], at[1] + 0.5, at[2])
        leaned = float(np.hypot(*(rig.ground_truth().stick_deflection_deg - start)))
        expected = math.degrees(math.atan2(2.0, lever_mm))
        assert abs(leaned - expected) <= 0.2 * expected, f"leaned {leaned:.2f} deg, a gripped cap {expected:.2f}"


def test_a_ball_in_its_dimple_goes_further_than_a_pure_roller():
    """Between a moving rigid plate and a fixed bowl a ball rolls at half the plate's speed (the
    plate level: 1.49 mm for a 3 mm drag, however hard it is pressed). Sunk in the yielding gel's
    dimple, the gel grips it around its flank too, nearer its centre than its top: it rolls on a
    smaller radius there and goes further, the more so the deeper the dimple (0.5 mm: 1.54 mm;
    1.2 mm: 1.82; docs/yielding-gel.md)."""
    with open_rig(f"sim:ball:{LEVEL}", seed=0) as rig:
        stage, at = pressed(rig, "ball", 1.2, seed=1)
        start = rig.ground_truth().object_pos_mm.copy()
        for _ in range(6):
            at = stage.move_to_holding_depth(at[0] + 0.5, at[1], at[2])
        moved = rig.ground_truth().object_pos_mm - start
        assert 1.65 <= moved[0] <= 3.0, f"the ball moved {moved[0]:.2f} mm for the carriage's 3"
        assert abs(moved[1]) < 0.3


def test_a_drag_loads_the_gel_sideways_so_the_imprint_shears():
    """The optics shear the imprint by the tangential load on the gel (gel_bench.py); on the
    yielding gel that load is on the tiles, not the pad (it read 0 N there before)."""
    with open_rig(f"sim:die:{LEVEL}", seed=0) as rig:
        stage, at = pressed(rig, "die", 0.5)
        stage.move_to_holding_depth(at[0] + 1.0, at[1], at[2])
        tangential = rig.world.pad_tangential_force_n()
        assert tangential[0] < -0.2, f"the gel's sideways load {tangential} N does not oppose a +x drag"


@pytest.mark.parametrize("task", ["ball", "stick", "die"])
def test_through_random_exploration_the_load_is_the_foundation_under_the_imprint(task):
    """The bed places its tiles on the patch the object presses every 20 ms (gel_bed.py): through
    the paper's random exploration (lifts, presses, a stick springing back from its stop, a die
    tipping) the load follows K times the drawn imprint's integral (the median 0.67-0.93 by task;
    the load relaxes up to 30 % and rings after a move), no pressed frame reads under a quarter of
    it (a patch left without tiles would), and where nothing is drawn the gel carries no load.
    A few frames read up to 3.3 x: a contact that slips at the edge of its friction cone pushes
    harder than its spring under MuJoCo's elliptic cones at impratio 100 (a stick cap creeping at
    its stop; docs/yielding-gel.md), so the upper bound is on the 95th percentile. (The tile bed
    before 2026-12-25: the stick read 1.2 N with nothing drawn, its cap's cylinder pressing tiles
    its drawn relief did not.)"""
    from tactile_studio.data.collect import CollectConfig, collect_episode, episode_rng

    with open_rig(f"sim:{task}:{LEVEL}", seed=0) as rig:
        grid = rig.sensor.grid
        loads, imprints = [], []

        def watch(step, frame, force):
            loads.append(force)
            imprints.append(K * float(rig.sensor.indentation_mm().sum()) * grid.mm_per_px**2)

        for i in range(4):
            collect_episode(rig, CollectConfig(episodes=1), episode_rng(0, i), watch=watch)
    loads, imprints = np.array(loads), np.array(imprints)
    pressed_frames = imprints > 0.3
    ratio = loads[pressed_frames] / imprints[pressed_frames]
    assert pressed_frames.sum() >= 20, f"only {pressed_frames.sum()} frames pressed"
    assert 0.55 <= np.median(ratio) <= 1.15, f"median load / (K x imprint) {np.median(ratio):.2f}"
    assert ratio.min() >= 0.25, f"a frame read {ratio.min():.2f} x K x imprint"
    assert np.percentile(ratio, 95) <= 2.0, f"95th percentile of load / (K x imprint) {np.percentile(ratio, 95):.2f}"
    free = imprints < 1e-6
    assert np.all(loads[free] < 0.05), f"{loads[free].max():.2f} N with nothing drawn"
