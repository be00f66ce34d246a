"""The bench level's camera and lights (``rig/sim/camera_bench.py``), through its public interface."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from tactile_studio.rig.sim.bench import CameraBench
from tactile_studio.rig.sim.camera_bench import BenchCamera
from tactile_studio.rig.sim.optics import GelOptics

H, W = 240, 320
CONFIG = CameraBench()


@pytest.fixture(scope="module")
def base() -> np.ndarray:
    """GelOptics' smooth, noise-free no-contact background: float32 (H, W, 3) levels."""
    return GelOptics(seed=0).background().astype(np.float32) + 0.5


@pytest.fixture
def cam() -> BenchCamera:
    return BenchCamera(CONFIG, H, W)


def uniform(level: float) -> np.ndarray:
    return np.full((H, W, 3), level, np.float32)


def centre(img: np.ndarray) -> np.ndarray:
    return img[H // 4:3 * H // 4, W // 4:3 * W // 4].astype(np.float64)


def reseed_short_on_time(cam: BenchCamera, max_on_time_s: float = 20.0) -> None:
    """Reseed with the first seed whose drawn on-time is below ``max_on_time_s`` (read back from gains)."""
    red_limit = 1.0 - CONFIG.warmup_drop[0] * (1.0 - math.exp(-max_on_time_s / CONFIG.warmup_s))
    for seed in range(10_000):
        cam.reseed(np.random.default_rng(seed))
        if cam.gains(0.0)[0] > red_limit:
            return
    raise AssertionError("no seed drew a short on-time")


def test_shapes_and_dtypes(cam, base):
    assert cam.vignetting_map.shape == cam.marks.shape == (H, W, 1)
    assert cam.vignetting_map.dtype == cam.marks.dtype == np.float32
    assert cam.gains(0.0).shape == (3,) and cam.gains(0.0).dtype == np.float32
    for img in (cam.background(base), cam.frame(base, None, 0.0), cam.frame(base, uniform(5.0), 0.0)):
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
    with pytest.raises(ValueError, match="shape"):
        cam.frame(base[:, :-1], None, 0.0)


def test_noise_between_two_frames_matches_config(cam, base):
    cam.reseed(np.random.default_rng(1))
    a, b = cam.frame(base, None, 5.0), cam.frame(base, None, 5.0)
    measured = (centre(a) - centre(b)).reshape(-1, 3).std(axis=0) / math.sqrt(2)
    expected = np.asarray(CONFIG.noise_std)
    assert np.all(np.abs(measured / expected - 1) < 0.25), f"noise std {measured.round(3)} vs config {expected}"


def test_warm_up_dims_the_lights_red_most(cam, base):
    reseed_short_on_time(cam)
    g = np.array([cam.gains(t) for t in (0.0, 60.0, 600.0, 1e6)])
    assert np.all(np.diff(g, axis=0) < 0), f"gains must fall while the LEDs warm up: {g}"
    np.testing.assert_allclose(g[-1], 1.0 - np.asarray(CONFIG.warmup_drop), atol=1e-6)

    early = np.mean([cam.frame(base, None, 0.0).astype(np.float64) for _ in range(8)], axis=0)
    late = np.mean([cam.frame(base, None, 600.0).astype(np.float64) for _ in range(8)], axis=0)
    fall = (early - late).reshape(-1, 3).mean(axis=0)  # R, G, B levels
    expected = base.reshape(-1, 3).mean(axis=0) * (g[0] - g[2])
    red_abs = np.abs(early - late)[..., 0].mean()
    assert red_abs > CONFIG.noise_std[0], f"red changes {red_abs:.2f} levels, no more than the noise"
    assert fall[0] > 2 * max(fall[1], fall[2]), f"fall R, G, B {fall.round(2)}: red should fall most"
    np.testing.assert_allclose(fall, expected, rtol=0.3, atol=0.3, err_msg=f"fall {fall.round(2)}")


def test_background_is_fixed_and_grows_stale(cam, base):
    first = cam.background(base)
    for seed in (1, 2):
        cam.reseed(np.random.default_rng(seed))
        assert np.array_equal(cam.background(base), first)
    assert np.array_equal(BenchCamera(CONFIG, H, W).background(base), first)

    reseed_short_on_time(cam)
    fresh = np.mean([cam.frame(base, None, 0.0) for _ in range(8)], axis=0) - first  # 8 frames: flicker averages out
    late = np.mean([cam.frame(base, None, CONFIG.max_on_time_s) for _ in range(8)], axis=0) - first
    fresh_red, late_red = -fresh[..., 0].mean(), -late[..., 0].mean()
    assert abs(fresh_red) < 0.3, f"a fresh frame is {fresh_red:.2f} levels below its background"
    assert late_red > max(2.0, 2 * CONFIG.noise_std[0]), f"a late frame is only {late_red:.2f} levels darker"


def test_same_seed_same_frames_other_seed_other_noise(base):
    delta = uniform(0.0)
    delta[100:140, 140:180] = 30.0

    def run(seed: int) -> list[np.ndarray]:
        cam = BenchCamera(CONFIG, H, W)
        cam.reseed(np.random.default_rng(seed))
        return [cam.frame(base, d, 0.04 * i) for i, d in enumerate((None, delta, delta, None))]

    a, again, other = run(7), run(7), run(8)
    assert all(np.array_equal(x, y) for x, y in zip(a, again, strict=True))
    changed = np.mean([np.mean(x != y) for x, y in zip(a, other, strict=True)])
    assert changed > 0.5, f"only {changed:.0%} of the pixels differ between two seeds"


def test_marks_are_persistent_dark_specks(cam):
    marks = cam.marks[..., 0]
    assert np.array_equal(marks, BenchCamera(CONFIG, H, W).marks[..., 0])
    assert marks.min() < 0.9 and marks.max() == 1.0
    blobs = cv2.connectedComponents((marks < 0.97).astype(np.uint8))[0] - 1  # specks and scratches
    assert CONFIG.dust_specks - 3 <= blobs <= CONFIG.dust_specks + CONFIG.scratches, f"{blobs} marks"
    assert np.mean(marks < 0.97) < 0.02, "marks cover a small part of the gel"

    flat = uniform(128.5)  # reads 128
    bg = cam.background(flat).astype(np.float64)
    row, col = np.unravel_index(np.argmin(bg.sum(axis=2)), bg.shape[:2])
    assert bg[row, col].max() < 128 * 0.9, f"darkest background pixel {bg[row, col]}"
    near = marks[max(row - 12, 0):row + 13, max(col - 12, 0):col + 13]  # the lens moves it up to ~10 px
    assert near.min() < 0.9, "a dark spot where the gel has no mark"
    frame = cam.frame(flat, None, 0.0).astype(np.float64)  # not reseeded: at power-on
    assert frame[row, col].max() < 128 * 0.9, f"{frame[row, col]} where the background has a speck"
    clean = cv2.erode((marks > 0.999).astype(np.uint8), np.ones((25, 25), np.uint8)) > 0  # no mark within 12 px
    assert np.median(frame[clean]) == 128 and np.all(bg[clean] == 128)


def dot_scene(x: float, y: float, level: float = 20.0) -> np.ndarray:
    """A dark gel with a small bright Gaussian dot at pixel (x, y) (column, row)."""
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    dot = 200.0 * np.exp(-((cols - x) ** 2 + (rows - y) ** 2) / (2 * 1.2**2))
    return np.repeat((level + dot)[..., None], 3, axis=2).astype(np.float32)


def centroid(cam: BenchCamera, x: float, y: float) -> np.ndarray:
    weight = cam.background(dot_scene(x, y)).astype(np.float64).sum(axis=2) - 3 * 20.0
    weight = np.clip(weight, 0.0, None)
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    return np.array([(weight * cols).sum(), (weight * rows).sum()]) / weight.sum()


def test_lens_distortion_barrel_moves_corners_in(cam):
    c = np.array([(W - 1) / 2, (H - 1) / 2])
    np.testing.assert_allclose(centroid(cam, *c), c, atol=0.05)

    # Barrel, k1 < 0: a scene point at radius r_u (half-diagonals) appears at r_u (1 + k1 r_u^2) < r_u.
    half_diag = math.hypot(W / 2, H / 2)
    marks = cam.marks[..., 0]
    for sx, sy in ((-1, -1), (1, -1), (-1, 1), (1, 1)):
        offset = 0.8 * np.array([sx * W / 2, sy * H / 2])  # r_u = 0.8 towards a corner
        r_u = np.hypot(*offset) / half_diag
        expected = c + offset * (1 + CONFIG.distortion_k1 * r_u**2)
        x, y = (c + offset).round().astype(int)
        if marks[y - 10:y + 11, x - 10:x + 11].min() > 0.99:  # a corner without marks on the way
            break
    else:
        raise AssertionError("every corner has a mark near its test dot")
    seen = centroid(cam, *(c + offset))
    moved = seen - (c + offset)
    assert np.dot(moved, offset) < 0 and np.linalg.norm(moved) > 4, f"dot moved by {moved.round(2)}"
    np.testing.assert_allclose(seen, expected, atol=0.3, err_msg=f"dot seen at {seen.round(2)}")


def test_vignetting_weakens_contact_at_the_rim(cam):
    flat, delta = uniform(100.0), uniform(40.0)
    cam.reseed(np.random.default_rng(5))
    touched = cam.frame(flat, delta, 0.0).astype(np.float64)
    cam.reseed(np.random.default_rng(5))  # the same flicker and noise
    change = (touched - cam.frame(flat, None, 0.0)).mean(axis=2)
    mid = np.median(change[H // 2 - 5:H // 2 + 5, W // 2 - 5:W // 2 + 5])
    corner = np.median(change[2:12, 2:12])
    assert mid > 0.9 * 40, f"centre change {mid:.1f}"
    assert corner < 0.7 * mid, f"corner change {corner:.1f} vs centre {mid:.1f}"
    assert cam.vignetting_map.max() <= 1.0 and cam.vignetting_map.min() == pytest.approx(1 - CONFIG.vignetting, abs=0.02)


def test_no_8x8_blocking_on_a_smooth_base(cam, base):
    cam.reseed(np.random.default_rng(2))
    frame = cam.frame(base, None, 10.0).astype(np.float64).mean(axis=2)
    for axis, name in ((1, "columns"), (0, "rows")):
        grad = np.abs(np.diff(frame, axis=axis))
        at = (np.arange(grad.shape[axis]) % 8) == 7
        boundary = grad.compress(at, axis=axis).mean()
        inside = grad.compress(~at, axis=axis).mean()
        assert boundary / inside < 1.1, f"8x8 block edges along {name}: ratio {boundary / inside:.3f}"
