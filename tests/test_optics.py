"""The simulated GelSight optics: a golden image, noise statistics, contact response, config.

Regenerate the golden image after a deliberate change of the look:
``python tests/test_optics.py --regen``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tactile_studio.errors import ConfigError
from tactile_studio.rig.sim.optics import GelOptics, OpticsConfig

GOLDEN = Path(__file__).parent / "golden" / "optics_golden.png"


def sphere_cap(x_mm, y_mm, *, cx=0.0, cy=0.0, radius_mm=3.5, depth_mm=1.0) -> np.ndarray:
    """float32 (H, W) indentation of a sphere pressed ``depth_mm`` into the gel."""
    r2 = (x_mm - cx) ** 2 + (y_mm - cy) ** 2
    z = np.sqrt(np.maximum(radius_mm**2 - r2, 0.0)) - (radius_mm - depth_mm)
    return np.maximum(z, 0.0).astype(np.float32)


def golden_map(optics: GelOptics) -> np.ndarray:
    """A fixed synthetic scene: a sphere cap left of centre and a straight ridge to the right."""
    x, y = optics.pixel_grid_mm()
    ridge = np.clip(0.6 - 2.0 * np.abs(x - 6.0 - 0.2 * y), 0.0, None) * (np.abs(y) < 7.0)
    return np.maximum(sphere_cap(x, y, cx=-5.0, cy=2.0), ridge).astype(np.float32)


def render_golden() -> np.ndarray:
    optics = GelOptics(OpticsConfig(), seed=0)
    return optics.render_clean(golden_map(optics))


@pytest.fixture(scope="module")
def optics() -> GelOptics:
    return GelOptics(seed=0)


def test_golden_image():
    assert GOLDEN.exists(), f"missing {GOLDEN}; run `python tests/test_optics.py --regen`"
    golden = cv2.cvtColor(cv2.imread(str(GOLDEN), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB).astype(np.int16)
    diff = np.abs(render_golden().astype(np.int16) - golden)
    assert diff.mean() < 1.0 and diff.max() < 8, f"mean {diff.mean():.2f}, max {diff.max()} levels off the golden"


def test_frame_shape_dtype_and_grid(optics):
    h, w = optics.native_size
    assert (h, w) == (240, 320)
    frame = optics.render(golden_map(optics))
    assert frame.shape == (h, w, 3) and frame.dtype == np.uint8
    assert optics.background().shape == (h, w, 3) and optics.background().dtype == np.uint8
    x, y = optics.pixel_grid_mm()
    assert x.shape == y.shape == (h, w) and x.dtype == np.float32
    # Columns grow with +x, rows with -y, origin at the centre, 0.1 mm pixels.
    assert x[0, 0] == pytest.approx(-15.95) and y[0, 0] == pytest.approx(11.95)
    assert x[0, 1] > x[0, 0] and y[1, 0] < y[0, 0]
    assert abs(x.mean()) < 1e-4 and abs(y.mean()) < 1e-4


def test_rejects_wrong_shape(optics):
    with pytest.raises(ValueError, match="shape"):
        optics.render(np.zeros((10, 10), np.float32))


def test_background_is_a_smooth_tint(optics):
    bg = optics.background().astype(np.float32)
    std = bg.reshape(-1, 3).std(axis=0)
    assert np.all(std > 5), "the background should be non-uniform"
    top, bottom = bg[:40].mean(axis=(0, 1)), bg[-40:].mean(axis=(0, 1))
    assert top[2] > top[0] and bottom[0] > top[0]  # teal above, warmer below
    hp = (bg - cv2.GaussianBlur(bg, (0, 0), 3))[10:-10, 10:-10]
    assert np.abs(hp).max() < 1.5, "the background should be smooth (low-frequency gradients only)"


def test_no_contact_is_background_plus_noise(optics):
    zeros = np.zeros(optics.native_size, np.float32)
    assert np.array_equal(optics.render_clean(zeros), optics.background())
    diffs = [optics.render(zeros).astype(np.float32) - optics.background() for _ in range(3)]
    for d in diffs:
        assert abs(d.mean()) < 0.5
        # Quantisation adds 1/12 level^2 to the configured variance.
        assert d.std() == pytest.approx(np.hypot(optics.config.noise_std, 12**-0.5), rel=0.1)


def test_noise_follows_the_seed():
    scene = golden_map(GelOptics(seed=0))
    a, b, c = GelOptics(seed=7), GelOptics(seed=7), GelOptics(seed=8)
    fa, fb, fc = a.render(scene), b.render(scene), c.render(scene)
    assert np.array_equal(fa, fb)
    assert not np.array_equal(fa, fc)
    assert not np.array_equal(fa, a.render(scene)), "successive frames should carry fresh noise"
    assert np.array_equal(a.background(), c.background()), "the background must not depend on the seed"
    quiet = GelOptics(OpticsConfig(noise_std=0.0), seed=1)
    assert np.array_equal(quiet.render(scene), quiet.render_clean(scene))


def test_deeper_press_changes_more(optics):
    x, y = optics.pixel_grid_mm()
    bg = optics.background().astype(np.int16)
    areas, peaks = [], []
    for depth_mm in (0.3, 0.6, 1.0):
        change = np.abs(optics.render_clean(sphere_cap(x, y, depth_mm=depth_mm)).astype(np.int16) - bg).max(axis=2)
        areas.append(int((change > 5).sum()))
        peaks.append(int(change.max()))
    assert areas[0] < areas[1] < areas[2]
    assert peaks[2] >= 40, f"a 1 mm press should change tens of levels, got {peaks[2]}"
    assert peaks[2] <= 200


def test_engraving_shows_inside_a_flat_contact(optics):
    h, w = optics.native_size
    face = np.zeros((h, w), np.float32)
    face[80:160, 100:220] = 0.8
    engraved = face.copy()
    engraved[110:130, 150:154] -= 0.4  # a 0.4 mm wide, 2 mm long groove
    change = np.abs(optics.render_clean(engraved).astype(np.int16) - optics.render_clean(face).astype(np.int16))
    assert change[105:135, 145:160].max() >= 30
    assert change[140:160, 110:130].max() <= 2  # far from the groove nothing moves


def test_markers_darken_the_background():
    plain = GelOptics(OpticsConfig(), seed=0).background().astype(np.float32)
    dotted = GelOptics(OpticsConfig(markers=True), seed=0).background().astype(np.float32)
    darker = (plain - dotted).max(axis=2) > 20
    assert 0.02 < darker.mean() < 0.2


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("height_px", 0),
        ("width_px", 12.5),
        ("mm_per_px", -0.1),
        ("noise_std", float("nan")),
        ("camera_blur_px", -1.0),
        ("light_elevation_deg", (35.0, 95.0, 35.0)),
        ("light_rgb", ((1.0, 0.0, 0.0),)),
        ("spread_weight", (0.5, 0.5, 0.5)),
        ("background_blobs", ((0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0),)),
        ("background_path", 42),
    ],
)
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        OpticsConfig(**{field: value})


def test_background_path_loads_a_real_frame(tmp_path):
    frame = np.zeros((120, 160, 3), np.uint8)
    frame[..., 0], frame[..., 1], frame[..., 2] = 200, 100, 50  # RGB
    path = tmp_path / "bg.png"
    cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    optics = GelOptics(OpticsConfig(background_path=str(path)), seed=0)
    bg = optics.background()
    assert bg.shape == (240, 320, 3)
    assert np.array_equal(bg[0, 0], [200, 100, 50])
    assert np.array_equal(optics.render_clean(np.zeros(optics.native_size, np.float32)), bg)


def test_background_path_errors(tmp_path):
    with pytest.raises(ConfigError, match="background_path"):
        GelOptics(OpticsConfig(background_path=str(tmp_path / "missing.png")))
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    with pytest.raises(ConfigError, match="background_path"):
        GelOptics(OpticsConfig(background_path=str(junk)))


if __name__ == "__main__":
    if "--regen" not in sys.argv[1:]:
        sys.exit("usage: python tests/test_optics.py --regen   (rewrites the golden image)")
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(GOLDEN), cv2.cvtColor(render_golden(), cv2.COLOR_RGB2BGR))
    print(f"wrote {GOLDEN}")
