"""Simulated GelSight optics: gel indentation height map -> GelSight-like RGB image.

No OpenGL: the gel is a height field, shaded on the CPU with numpy and cv2.

Pipeline (what :meth:`GelOptics.render` does to ``indent_mm: float32 (H, W)``):

1. Gel spreading. The elastomer does not follow an object's edge sharply: a weighted blur
   pyramid of the indentation (computed at a reduced resolution), then the contact core is
   re-imposed with ``max(raw, spread)`` so the contact keeps the object's shape while the
   surrounding gel slopes smoothly.
2. Shading. Surface normals from the gradient of the spread map (mm per mm), the slope
   softly capped at ``max_slope`` (a real gel's colour saturates on steep walls, which keeps
   small slopes vivid without blowing out rims); three coloured lights at low elevation, each
   adding ``gain * (l.n - l.n_flat)``, so a flat gel shows the background only.
3. A smooth, non-uniform tinted background (procedural, or a real frame from
   ``background_path``), optional printed markers, a camera blur, then noise.

Sensor frame: column index grows with +x, row index grows with -y (looking down on the gel
from above, y up on the page); origin at the image centre.

The golden image of ``tests/test_optics.py`` is rewritten with
``python tests/test_optics.py --regen`` after a deliberate change of the look.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.imageio import read_image

Triple = tuple[float, float, float]


@dataclass(frozen=True)
class OpticsConfig:
    """Every optical parameter of the simulated sensor. Angles in degrees, colours in levels."""

    height_px: int = 240
    width_px: int = 320
    mm_per_px: float = 0.1  # field of view 32 x 24 mm, about a GelSight Mini's
    # Lights, one entry per light. Azimuth in the sensor frame, from +x towards +y; the
    # defaults put red at the top, green to the right and blue low left, as the Mini shows.
    light_rgb: tuple[Triple, Triple, Triple] = ((300.0, 0.0, 0.0), (0.0, 170.0, 0.0), (0.0, 0.0, 200.0))
    light_azimuth_deg: Triple = (110.0, 350.0, 240.0)
    light_elevation_deg: Triple = (35.0, 35.0, 35.0)  # low lights: strong colour on slopes
    # Gel spreading: Gaussian sigmas (mm) and weights; weights sum <= 1 so the gel never
    # rises above the object that pushes it.
    spread_sigma_mm: tuple[float, ...] = (0.5, 1.2, 3.0)
    spread_weight: tuple[float, ...] = (0.3, 0.3, 0.25)
    # Procedural background: vignette * (base + sum of Gaussian blobs). Blob = (x, y, sx, sy,
    # r, g, b) with positions and sigmas in half-widths / half-heights of the image, y up.
    # Teal top, magenta centre, warm bottom, darker sides: a GelSight Mini's no-contact frame.
    background_rgb: Triple = (36.0, 98.0, 91.0)
    background_blobs: tuple[tuple[float, ...], ...] = (
        (-0.55, 1.0, 1.7, 0.9, 6.0, 22.0, 43.0),
        (-0.1, 0.07, 0.73, 0.37, 80.0, 2.0, 40.0),
        (-0.05, -0.63, 0.73, 0.46, 79.0, 5.0, 0.0),
    )
    background_vignette: float = 0.15  # corner darkening strength, 0 = none
    background_path: str | None = None  # start from a real background frame (RGB PNG) instead
    max_slope: float = 0.6  # soft cap of the gel slope (mm/mm) the lights see; 0 = none
    camera_blur_px: float = 1.2  # Gaussian sigma of the lens + demosaic blur; 0 = none
    noise_std: float = 1.0  # levels, per channel, i.i.d. per pixel
    # Printed markers (off by default). They sit at rest positions: no shear is modelled.
    markers: bool = False
    marker_pitch_mm: float = 1.6
    marker_radius_mm: float = 0.25
    marker_rgb: Triple = (20.0, 20.0, 20.0)

    def __post_init__(self) -> None:
        for name in ("height_px", "width_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 8:
                raise ConfigError(f"OpticsConfig.{name} must be an integer >= 8, got {value!r}")
            object.__setattr__(self, name, int(value))
        self._positive("mm_per_px")
        self._positive("marker_pitch_mm")
        self._positive("marker_radius_mm")
        for name in ("background_vignette", "max_slope", "camera_blur_px", "noise_std"):
            self._positive(name, allow_zero=True)
        colours = self._sequence("light_rgb", self.light_rgb, 3)
        object.__setattr__(self, "light_rgb", tuple(self._numbers(f"light_rgb[{i}]", c, 3) for i, c in enumerate(colours)))
        self._set_numbers("light_azimuth_deg", 3)
        elevations = self._set_numbers("light_elevation_deg", 3)
        if not all(0.0 < e < 90.0 for e in elevations):
            raise ConfigError(f"OpticsConfig.light_elevation_deg must lie in (0, 90) degrees, got {elevations}")
        sigmas = self._set_numbers("spread_sigma_mm")
        weights = self._set_numbers("spread_weight")
        if len(sigmas) != len(weights) or not sigmas:
            raise ConfigError("OpticsConfig.spread_weight must have one weight per spread_sigma_mm entry")
        if min(sigmas) <= 0 or min(weights) < 0 or sum(weights) > 1.0 + 1e-9:
            raise ConfigError(f"OpticsConfig.spread_weight/spread_sigma_mm: sigmas > 0, weights >= 0 summing "
                              f"to at most 1, got {sigmas} / {weights}")
        self._set_numbers("background_rgb", 3)
        self._set_numbers("marker_rgb", 3)
        blobs = self._sequence("background_blobs", self.background_blobs)
        blobs = tuple(self._numbers(f"background_blobs[{i}]", b, 7) for i, b in enumerate(blobs))
        if any(b[2] <= 0 or b[3] <= 0 for b in blobs):
            raise ConfigError("OpticsConfig.background_blobs: sigmas (entries 2 and 3) must be > 0")
        object.__setattr__(self, "background_blobs", blobs)
        if not isinstance(self.markers, bool):
            raise ConfigError(f"OpticsConfig.markers must be True or False, got {self.markers!r}")
        if self.background_path is not None:
            if not isinstance(self.background_path, (str, os.PathLike)):
                raise ConfigError(f"OpticsConfig.background_path must be a path or None, got {self.background_path!r}")
            object.__setattr__(self, "background_path", os.fspath(self.background_path))

    def _positive(self, name: str, *, allow_zero: bool = False) -> None:
        value = getattr(self, name)
        ok = isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and math.isfinite(value)
        if not ok or value < 0 or (value == 0 and not allow_zero):
            bound = ">= 0" if allow_zero else "> 0"
            raise ConfigError(f"OpticsConfig.{name} must be a finite number {bound}, got {value!r}")
        object.__setattr__(self, name, float(value))

    @staticmethod
    def _sequence(name: str, value, length: int | None = None) -> tuple:
        if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
            raise ConfigError(f"OpticsConfig.{name} must be a sequence, got {value!r}")
        if length is not None and len(value) != length:
            raise ConfigError(f"OpticsConfig.{name} must have {length} entries, got {len(value)}")
        return tuple(value)

    @classmethod
    def _numbers(cls, name: str, value, length: int | None = None) -> tuple[float, ...]:
        out = cls._sequence(name, value, length)
        try:
            out = tuple(float(v) for v in out)
        except (TypeError, ValueError):
            raise ConfigError(f"OpticsConfig.{name} must hold numbers, got {value!r}") from None
        if not all(math.isfinite(v) for v in out):
            raise ConfigError(f"OpticsConfig.{name} must hold finite numbers, got {value!r}")
        return out

    def _set_numbers(self, name: str, length: int | None = None) -> tuple[float, ...]:
        value = self._numbers(name, getattr(self, name), length)
        object.__setattr__(self, name, value)
        return value


class GelOptics:
    """Renders gel indentation height maps as GelSight-like RGB frames.

    Everything that does not depend on the indentation (background, light matrix, noise
    bank, markers, work buffers) is computed here, once. Rendering reuses the work buffers,
    so one instance must not render from two threads at once.

    Args:
        config: the optical parameters; defaults to :class:`OpticsConfig`'s.
        seed: drives the camera noise only; the background is fixed by the config.
    """

    def __init__(self, config: OpticsConfig | None = None, *, seed: int | np.random.Generator | None = 0):
        self.config = config = config if config is not None else OpticsConfig()
        self._rng = np.random.default_rng(seed)
        h, w = config.height_px, config.width_px
        cols = (np.arange(w, dtype=np.float32) + 0.5 - w / 2) * config.mm_per_px
        rows = (h / 2 - np.arange(h, dtype=np.float32) - 0.5) * config.mm_per_px
        self._x_mm, self._y_mm = (a.astype(np.float32) for a in np.meshgrid(cols, rows))  # (H, W) each

        # Light matrix K (3, 4): delta_rgb = K @ (p, q, n_z, 1) = sum_i rgb_i * (l_i.n - l_i.z) for the
        # unit normal n = (-p, -q, n_z) that _shade derives from the slopes; a flat gel changes nothing.
        az = np.deg2rad(config.light_azimuth_deg)
        el = np.deg2rad(config.light_elevation_deg)
        lights = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)  # (3 lights, xyz)
        rgb = np.asarray(config.light_rgb, dtype=np.float64)  # (3 lights, 3 channels)
        k = np.zeros((3, 4))
        k[:, 0] = -rgb.T @ lights[:, 0]
        k[:, 1] = -rgb.T @ lights[:, 1]
        k[:, 2] = rgb.T @ lights[:, 2]
        k[:, 3] = -k[:, 2]
        self._light_matrix = k.astype(np.float32)  # (3, 4)

        # Spread pyramid: blur at 1/factor resolution; the smallest sigma stays >= 1 coarse pixel.
        sigmas_px = np.asarray(config.spread_sigma_mm) / config.mm_per_px
        self._factor = int(max(1, min(4, math.floor(sigmas_px.min()))))
        self._coarse_size = (math.ceil(w / self._factor), math.ceil(h / self._factor))  # cv2 (w, h)
        self._spread = [(float(s) / self._factor, float(wt)) for s, wt in zip(sigmas_px, config.spread_weight, strict=True)
                        if wt > 0]
        self._blur_ksize = 2 * math.ceil(2.5 * config.camera_blur_px) + 1 if config.camera_blur_px > 0 else 0
        self._slope_a = 1.0 / config.max_slope**2 if config.max_slope > 0 else 0.0
        coarse_hw = (self._coarse_size[1], self._coarse_size[0])
        self._buf = {name: np.empty(coarse_hw, np.float32) for name in ("coarse", "acc", "blur")}
        self._buf.update({name: np.empty((h, w), np.float32) for name in ("height", "gx", "gy", "s", "g2", "tmp")})
        self._buf.update({name: np.empty((h, w, 3), np.float32) for name in ("pqs", "delta", "delta2", "img")})

        background = self._load_background() if config.background_path else self._procedural_background()
        self._marker_keep = None  # (H, W, 1) transmitted fraction, markers only
        if config.markers:
            alpha = self._marker_alpha()[..., None]
            background = background * (1 - alpha) + alpha * np.asarray(config.marker_rgb, np.float32)
            self._marker_keep = (1 - alpha).astype(np.float32)
        self._background_u8 = np.clip(np.rint(background), 0, 255).astype(np.uint8)  # (H, W, 3)
        self._base = self._background_u8.astype(np.float32) + 0.5  # + 0.5: truncation rounds
        # Noise bank: drawing 230k normals per frame costs more than the whole render, so
        # frames take random windows (and signs) of a larger bank. The bank is fixed (like
        # the background); the seed picks the windows, so reseed() alone replays a sequence.
        bank_size = 4 * h * w * 3 if config.noise_std > 0 else 0
        bank_rng = np.random.default_rng(0x6E15E)
        self._noise_bank = bank_rng.standard_normal(bank_size, dtype=np.float32) * np.float32(config.noise_std)

    def reseed(self, seed: int | np.random.Generator | None) -> None:
        """Restart the noise sequence (the noise bank stays): frames after a seeded reset repeat."""
        self._rng = np.random.default_rng(seed)

    @property
    def native_size(self) -> tuple[int, int]:
        """(H, W) of the rendered frames."""
        return self.config.height_px, self.config.width_px

    def pixel_grid_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x_mm, y_mm)``, each float32 (H, W): the pixel centres in the sensor frame."""
        return self._x_mm.copy(), self._y_mm.copy()

    def background(self) -> np.ndarray:
        """The no-contact frame without noise (the median of many frames): RGB uint8 (H, W, 3)."""
        return self._background_u8.copy()

    def base_levels(self) -> np.ndarray:
        """The no-contact frame as float32 levels (H, W, 3), for a camera model to build on:
        its uint8 values + 0.5, so that truncating to uint8 rounds. Shared: do not write to it."""
        return self._base

    def shading(self, indent_mm: np.ndarray) -> np.ndarray | None:
        """The colour change float32 (H, W, 3) that ``indent_mm`` causes (None: no contact),
        for a camera model to build on. A buffer, valid until the next render."""
        raw = self._checked(indent_mm)
        if float(raw.max()) <= 0.0:
            return None
        return self._shade(np.maximum(raw, 0.0) if raw.min() < 0.0 else raw)

    def render(self, indent_mm: np.ndarray) -> np.ndarray:
        """A noisy frame, RGB uint8 (H, W, 3), of the gel pushed in by ``indent_mm`` float32 (H, W)."""
        return self._render(indent_mm, noisy=True)

    def render_clean(self, indent_mm: np.ndarray) -> np.ndarray:
        """As :meth:`render`, without noise (deterministic; for golden tests)."""
        return self._render(indent_mm, noisy=False)

    def _checked(self, indent_mm: np.ndarray) -> np.ndarray:
        raw = np.asarray(indent_mm, dtype=np.float32)
        if raw.shape != self.native_size:
            raise ValueError(f"indent_mm must have shape {self.native_size} (H, W), got {raw.shape}")
        if not math.isfinite(float(raw.max())):
            raise ValueError("indent_mm holds NaN or infinite values")
        return raw

    def _render(self, indent_mm: np.ndarray, *, noisy: bool) -> np.ndarray:
        raw = self._checked(indent_mm)
        peak = float(raw.max())
        img = self._buf["img"]
        if peak <= 0.0:  # no contact: the background shows through everywhere
            img[:] = self._base
        else:
            if raw.min() < 0.0:  # negative = not touching
                raw = np.maximum(raw, 0.0)
            np.add(self._shade(raw), self._base, out=img)
        if noisy and self.config.noise_std > 0:
            self._add_noise(img)
        np.clip(img, 0.0, 255.0, out=img)
        return img.astype(np.uint8)

    def _shade(self, raw: np.ndarray) -> np.ndarray:
        """The colour change float32 (H, W, 3) that the indentation ``raw`` (H, W) causes.

        Writes into preallocated buffers: fresh 300 kB arrays per call cost more than the maths.
        The result is a buffer too, valid until the next call.
        """
        b = self._buf
        coarse = raw
        if self._factor > 1:
            coarse = cv2.resize(raw, self._coarse_size, dst=b["coarse"], interpolation=cv2.INTER_AREA)
        acc = b["acc"]
        acc.fill(0.0)
        for sigma, weight in self._spread:
            cv2.GaussianBlur(coarse, (0, 0), sigma, dst=b["blur"], borderType=cv2.BORDER_REPLICATE)
            cv2.scaleAdd(b["blur"], weight, acc, dst=acc)
        height = b["height"]
        if self._factor > 1:
            cv2.resize(acc, (raw.shape[1], raw.shape[0]), dst=height, interpolation=cv2.INTER_LINEAR)
        else:
            height[:] = acc
        cv2.max(height, raw, dst=height)  # re-impose the contact core
        scale = 1.0 / (8.0 * self.config.mm_per_px)  # Sobel 3x3 sums 8 px-differences: mm per mm
        gx, gy, s, tmp = b["gx"], b["gy"], b["s"], b["tmp"]
        cv2.Sobel(height, cv2.CV_32F, 1, 0, dst=gx, ksize=3, scale=scale, borderType=cv2.BORDER_REPLICATE)
        cv2.Sobel(height, cv2.CV_32F, 0, 1, dst=gy, ksize=3, scale=-scale, borderType=cv2.BORDER_REPLICATE)  # rows: -y
        # Normal n = (-gx, -gy, 1) r with the slope softly capped at max_slope (a = 1/max_slope^2):
        # r = 1/sqrt(1 + (1 + a) g^2), and n.z = sqrt(1 + a g^2) r.
        a = self._slope_a
        g2 = b["g2"]
        np.multiply(gx, gx, out=g2)
        np.multiply(gy, gy, out=tmp)
        g2 += tmp
        np.multiply(g2, 1.0 + a, out=s)
        s += 1.0
        cv2.sqrt(s, dst=s)
        np.reciprocal(s, out=s)  # r
        gx *= s
        gy *= s
        if a > 0:
            g2 *= a
            g2 += 1.0
            cv2.sqrt(g2, dst=g2)
            s *= g2
        cv2.merge([gx, gy, s], dst=b["pqs"])  # (H, W, 3): p, q, n.z
        delta = cv2.transform(b["pqs"], self._light_matrix, dst=b["delta"])  # (H, W, 3) levels
        if self._marker_keep is not None:
            delta *= self._marker_keep
        if self._blur_ksize:
            k = self._blur_ksize
            delta = cv2.GaussianBlur(delta, (k, k), self.config.camera_blur_px, dst=b["delta2"],
                                     borderType=cv2.BORDER_REPLICATE)
        return delta

    def _add_noise(self, img: np.ndarray) -> None:
        """Add a random window of the noise bank, with a random sign, to ``img`` (H, W, 3) in place."""
        n = img.size
        start = int(self._rng.integers(0, self._noise_bank.size - n + 1))
        window = self._noise_bank[start:start + n].reshape(img.shape)
        if self._rng.random() < 0.5:
            img += window
        else:
            img -= window

    def _procedural_background(self) -> np.ndarray:
        cfg = self.config
        u = self._x_mm / (cfg.width_px * cfg.mm_per_px / 2)  # (H, W), -1..1 left to right
        v = self._y_mm / (cfg.height_px * cfg.mm_per_px / 2)  # (H, W), -1..1 bottom to top
        out = np.empty((cfg.height_px, cfg.width_px, 3), np.float32)
        out[:] = np.asarray(cfg.background_rgb, np.float32)
        for bx, by, sx, sy, *blob_rgb in cfg.background_blobs:
            g = np.exp(-((u - bx) ** 2 / (2 * sx * sx) + (v - by) ** 2 / (2 * sy * sy)))
            out += g[..., None] * np.asarray(blob_rgb, np.float32)
        aspect = cfg.height_px / cfg.width_px
        vignette = 1.0 / (1.0 + cfg.background_vignette * (u * u + (v * aspect) ** 2)) ** 2
        return out * vignette[..., None]

    def _load_background(self) -> np.ndarray:
        path = self.config.background_path
        if not os.path.isfile(path):
            raise ConfigError(f"OpticsConfig.background_path: no such file {path!r}")
        try:
            rgb = read_image(Path(path))  # the one validated reader: RGB uint8
        except RecordingError as exc:
            raise ConfigError(f"OpticsConfig.background_path: {exc} (expected a colour PNG of a no-contact frame)") from None
        h, w = self.native_size
        if rgb.shape[:2] != (h, w):
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        return rgb.astype(np.float32)

    def _marker_alpha(self) -> np.ndarray:
        """(H, W) float32 coverage of the marker dots, antialiased over about one pixel."""
        cfg = self.config
        pitch = cfg.marker_pitch_mm
        dx = (self._x_mm + pitch / 2) % pitch - pitch / 2  # offset to the nearest dot, mm
        dy = (self._y_mm + pitch / 2) % pitch - pitch / 2
        dist_px = (np.sqrt(dx * dx + dy * dy) - cfg.marker_radius_mm) / cfg.mm_per_px
        return np.clip(0.5 - dist_px, 0.0, 1.0).astype(np.float32)
