"""The simulated rig's ideal level behaves like a bench: what rolls, springs back, tips over,
presses in. (What the bench level adds on top: tests/test_sim_bench.py.)"""

import numpy as np
import pytest

from tactile_studio.rig import open_rig
from tactile_studio.rig.images import pressure_centroid_px


def image_centroid_mm(rig) -> np.ndarray:
    """The pressure centre seen in the sensor's image, in sensor-frame mm."""
    col, row = pressure_centroid_px(rig.sensor.read(), rig.sensor.background())
    grid = rig.sensor.grid
    h, w = grid.shape
    s = grid.mm_per_px
    return np.array([(col + 0.5 - w / 2) * s, (h / 2 - row - 0.5) * s])


@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, 1.0), (-0.7071, 0.7071)])
def test_ball_rolls_opposite_to_the_sensor_at_half_its_speed(direction):
    with open_rig("sim:ball:ideal", seed=1) as rig:
        rig.press(0.8)
        before_img, before_true = image_centroid_mm(rig), rig.ground_truth().contact_centroid_mm
        d = 2.0 * np.asarray(direction)
        for _ in range(2):
            rig.stage.move_by(d[0], d[1], 0.0)
        sensor_moved = 2 * d
        image_moved = image_centroid_mm(rig) - before_img
        true_moved = rig.ground_truth().contact_centroid_mm - before_true
        for moved in (image_moved, true_moved):
            along = moved @ sensor_moved / (sensor_moved @ sensor_moved)
            across = np.linalg.norm(moved - along * sensor_moved)
            assert -0.6 < along < -0.4, f"contact moved {along:.2f} x the sensor's motion"
            assert across < 0.3
        assert rig.ground_truth().force_n > 0.5  # still pressed: it rolled, not lost


def test_ball_drifts_back_to_the_middle_after_lifting():
    with open_rig("sim:ball:ideal", seed=2) as rig:
        rig.press(0.8)
        for _ in range(3):
            rig.stage.move_by(-3.0, 0.0, 0.0)
        off_centre = np.linalg.norm(rig.ground_truth().object_pos_mm[:2])
        assert off_centre > 3.0
        rig.stage.move_by(0.0, 0.0, 8.0)
        rig.world.settle(3.0)
        assert np.linalg.norm(rig.ground_truth().object_pos_mm[:2]) < 0.5 * off_centre


def test_stick_deflects_when_dragged_and_springs_back_after_a_lift():
    with open_rig("sim:stick:ideal", seed=0) as rig:
        rig.press(0.8)
        for _ in range(2):
            rig.stage.move_by(2.0, 0.0, 0.0)
        bent = rig.ground_truth().stick_deflection_deg
        assert bent[1] > 8.0, f"stick deflection {bent}"  # +x drag tilts about +y
        assert abs(bent[0]) < 1.0
        assert bent[1] <= 22.5  # within the pivot's range
        rig.stage.move_by(0.0, 0.0, 6.0)
        rig.world.settle(0.5)
        assert np.all(np.abs(rig.ground_truth().stick_deflection_deg) < 0.5)


def test_stick_deflection_is_bounded_by_its_range():
    with open_rig("sim:stick:ideal", seed=0) as rig:
        rig.press(1.2)
        for _ in range(4):
            rig.stage.move_by(0.0, -3.0, 0.0)
        assert np.all(np.abs(rig.ground_truth().stick_deflection_deg) <= 22.5)


def test_die_rolls_to_a_neighbouring_face_and_reset_restores_the_start_face():
    with open_rig("sim:die:ideal", seed=0) as rig:
        task = rig.world.task
        start = rig.ground_truth().die_top_face
        assert start == task.start_face
        rig.press(0.8)
        for _ in range(3):
            rig.stage.move_by(4.0, 0.0, 0.0)
        rig.stage.move_by(0.0, 0.0, 10.0)
        rig.world.settle(0.5)
        after = rig.ground_truth().die_top_face
        assert after != start
        shared = set(task.faces[task.face_index(start)]) & set(task.faces[task.face_index(after)])
        assert len(shared) == 2, "a roll tips the die over one edge onto a neighbour"
        rig.reset()
        assert rig.ground_truth().die_top_face == start


def test_die_faces_are_numbered_once_with_opposites_summing_to_21():
    with open_rig("sim:die:ideal") as rig:
        task = rig.world.task
        assert sorted(task.numbers) == list(range(1, 21))
        for i, n in enumerate(task.normals):
            j = int(np.argmin(task.normals @ n))
            assert task.numbers[i] + task.numbers[j] == 21


@pytest.mark.parametrize("spec", ["sim:ball:ideal", "sim:stick:ideal", "sim:die:ideal"])
def test_deeper_press_gives_larger_contact_area_and_force(spec):
    readings = []
    for depth in (0.3, 0.9):
        with open_rig(spec, seed=0) as rig:
            rig.press(depth)
            readings.append(rig.ground_truth())
    shallow, deep = readings
    assert deep.force_n > shallow.force_n > 0.0
    assert deep.contact_area_mm2 > shallow.contact_area_mm2 > 0.0


@pytest.mark.parametrize("spec", ["sim:ball:ideal", "sim:stick:ideal", "sim:die:ideal"])
def test_typical_presses_indent_a_third_to_one_and_a_half_mm_at_half_to_five_newtons(spec):
    with open_rig(spec, seed=0) as rig:
        rig.press(0.8)
        truth = rig.ground_truth()
    assert 0.3 <= truth.max_indent_mm <= 1.5
    assert 0.5 <= truth.force_n <= 5.0


@pytest.mark.parametrize("spec", ["sim:ball:ideal", "sim:stick:ideal", "sim:die:ideal"])
def test_without_contact_the_image_is_the_background_within_the_noise(spec):
    with open_rig(spec, seed=0) as rig:
        assert rig.ground_truth().force_n == 0.0
        diff = rig.sensor.read().astype(float) - rig.sensor.background().astype(float)
        noise = rig.sensor.optics.config.noise_std
        assert abs(diff.mean()) < 0.5
        assert diff.std() < 1.5 * noise + 0.5


@pytest.mark.parametrize("spec", ["sim:ball:ideal", "sim:die:ideal"])
def test_the_same_seed_gives_the_same_frames(spec):
    def run(seed):
        with open_rig(spec, seed=seed) as rig:
            rig.reset()
            rig.press(0.6)
            frames = [rig.sensor.read()]
            for move in [(2.0, 0.0, 0.0), (0.0, -2.0, -0.2)]:
                rig.stage.move_by(*move)
                frames.append(rig.sensor.read())
            return np.stack(frames), rig.ground_truth().object_pos_mm

    a, pa = run(3)
    b, pb = run(3)
    c, _ = run(4)
    assert np.array_equal(a, b) and np.array_equal(pa, pb)
    assert not np.array_equal(a, c)


def test_resets_are_seeded_and_vary():
    with open_rig("sim:ball:ideal", seed=0) as rig:
        rig.reset(seed=11)
        first = rig.ground_truth().object_pos_mm
        rig.reset(seed=11)
        again = rig.ground_truth().object_pos_mm
        rig.reset(seed=12)
        other = rig.ground_truth().object_pos_mm
    assert np.allclose(first, again)
    assert not np.allclose(first, other)


def test_an_episode_depends_only_on_its_reset_seed_not_on_the_history():
    def episode(rig):
        rig.reset(seed=42)
        rig.press(0.6)
        rig.stage.move_by(3.0, 1.0, 0.0)
        return rig.sensor.read(), rig.ground_truth().object_pos_mm

    with open_rig("sim:die:ideal", seed=0) as fresh:
        a, pa = episode(fresh)
    with open_rig("sim:die:ideal", seed=5) as used:
        used.press(1.0)
        used.stage.move_by(-4.0, 2.0, 0.0)
        b, pb = episode(used)
    assert np.array_equal(a, b) and np.array_equal(pa, pb)


def test_the_tasks_pixel_grid_and_the_optics_grid_agree():
    from tactile_studio.rig.sim.optics import GelOptics
    from tactile_studio.rig.sim.rig import pixel_grid

    optics = GelOptics()
    grid = pixel_grid(optics.config)
    x_mm, y_mm = optics.pixel_grid_mm()
    assert np.allclose(grid.x_mm, x_mm[0], atol=1e-5) and np.allclose(grid.y_mm, y_mm[:, 0], atol=1e-5)


@pytest.mark.parametrize("spec", ["sim:ball:ideal", "sim:die:ideal"])
def test_the_gel_bottoms_out_at_its_3_mm_travel(spec):
    with open_rig(spec, seed=0) as rig:
        rig.press(0.0)
        world = rig.world
        assert world.config.gel_travel_mm == 3.0  # the README's travel
        contact = rig.stage.position_mm
        # Drive the carriage 4 mm past first contact, below the stage's own travel box (the
        # world does not check it): the servo then pushes with ~200 N.
        for extra_mm in (2.5, 3.5, 4.0):
            world.move(contact - [0.0, 0.0, extra_mm])
            assert world.gel_compression_mm() <= 3.0 + 0.01  # soft before: 3.4 mm at 3.5, 4.4 at 4.5
        assert world.gel_compression_mm() >= 2.99  # bottomed out
        # The load cell sits behind the backing: it reads the whole load, not the spring's 9.9 N.
        assert rig.force_n() > 50.0 and rig.ground_truth().force_n == pytest.approx(rig.force_n())


def test_a_shorter_gel_travel_is_a_hard_stop_too():
    from tactile_studio.rig.sim.rig import open_sim_rig
    from tactile_studio.rig.sim.world import PhysicsConfig

    with open_sim_rig("die", level="plate", seed=0, physics=PhysicsConfig(gel_travel_mm=1.0)) as rig:  # the plate's travel
        rig.press(2.0)  # 2 mm past first contact through the stage
        assert 0.98 <= rig.world.gel_compression_mm() <= 1.05
