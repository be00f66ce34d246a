"""What a real UVC GelSight camera and its LEDs add to the ideal optical image (the bench level).

:class:`~tactile_studio.rig.sim.optics.GelOptics` gives a noise-free background ``base`` and a
contact shading ``delta`` (float32 (H, W, 3), levels, RGB). :meth:`BenchCamera.frame` turns them
into one camera frame, in the order light takes:

1. Lights: ``(base + delta * vignetting_map) * gains(t) * (1 + flicker)``. The rim of the gel is
   lit less, so a contact there changes the colour less (``base`` has its vignetting already);
   the LEDs dim as they warm up (red most), and flicker by one common draw per frame.
2. Marks: dust specks and faint scratches on the gel, a fixed transmission map (the same
   sensor always carries the same marks, whatever the episode seeds).
3. Lens: barrel distortion ``r_d = r_u (1 + k1 r_u^2)``, radii normalised to the half-diagonal,
   applied with ``cv2.remap`` (bilinear, replicated border) to the 8-bit image (cv2 remaps
   uint8 about twice as fast as uint16 or float32).
4. Sensor noise, per channel, in pixel space after the lens: a random window (and sign) of a
   fixed bank of rounded normals, as in GelOptics (fresh normals per frame cost too much).

No JPEG round trip at 320x240. A GelSight Mini streams MJPEG at its native resolution
(3280x2464; the SDKs crop a 1/7 border and resize, about 7x, to 320x240), so its 8x8 blocks
are about one output pixel and its error far below one level: the reference frame shows no
block edges (ratio 1.00). Re-encoding at 320x240 (quality 90) does not match it: a
smooth background then shows 8x8 block edges (boundary/interior gradient ratio 2.2 with the
noise before the encoder, 1.16 with it after) and the encoder removes a third to a half of the
sensor noise, whose ``noise_std`` was measured on the real, already compressed, frames.

Levels follow GelOptics: a level's 8-bit value is its integer part (GelOptics stores its
background as ``uint8 + 0.5``), so the 8-bit images here truncate, as ``GelOptics.render`` does.
Frame rows grow downwards, columns to the right; the distortion centre is the image centre.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from tactile_studio.errors import ConfigError
from tactile_studio.rig.sim.bench import CameraBench

MARKS_SEED = 0x5C7A7C4  # the marks of "this" sensor: fixed, never drawn from an episode's seed
NOISE_BANK_SEED = 0xB3AC4  # the noise bank is fixed too; the episode's generator picks windows
TRUNCATE = -0.5 + 1 / 1024  # cv2 rounds: round(x - 0.499) is x's integer part, as GelOptics truncates


class BenchCamera:
    """What a real UVC GelSight camera and its LEDs add to the ideal optical image.

    Everything that does not change per frame (vignetting, distortion maps, marks, noise bank,
    work buffers) is computed here; one instance must not render from two threads at once.

    Attributes:
        vignetting_map: float32 (H, W, 1), read-only: the lights' relative level, 1 at the
            centre, ``1 - config.vignetting`` at the corners; it scales the contact shading.
        marks: float32 (H, W, 1), read-only: the light the gel's marks let through (1 = clean).

    Args:
        config: the camera and light parameters of the bench level.
        height_px: H of the frames.
        width_px: W of the frames.
    """

    def __init__(self, config: CameraBench, height_px: int, width_px: int):
        self.config = config
        h, w = self._shape = (int(height_px), int(width_px))
        if h < 8 or w < 8:
            raise ConfigError(f"BenchCamera: frames of at least 8x8 px, got {h}x{w}")
        cols = np.arange(w, dtype=np.float64) - (w - 1) / 2
        rows = np.arange(h, dtype=np.float64) - (h - 1) / 2
        dx, dy = np.meshgrid(cols, rows)  # (H, W) each, px from the centre
        half_diag = math.hypot(w / 2, h / 2)
        r2 = (dx * dx + dy * dy) / half_diag**2  # (H, W), 1 at the corners

        vignetting = (1.0 - config.vignetting * r2).astype(np.float32)[..., None]  # (H, W, 1)
        self._vig3 = np.repeat(vignetting, 3, axis=2)  # (H, W, 3) for cv2's per-element ops
        self._map1, self._map2 = self._distortion_maps(dx, dy, half_diag, config.distortion_k1)
        marks = self._draw_marks(h, w, config.dust_specks, config.scratches)  # (H, W, 1)
        self._marks3 = np.repeat(marks, 3, axis=2)  # (H, W, 3)
        self.vignetting_map = vignetting
        self.marks = marks
        for a in (self.vignetting_map, self.marks, self._vig3, self._marks3):
            a.flags.writeable = False

        # Noise bank (pixels, channels): rounded normals, as frames are integer. noise_std was
        # measured on 8-bit frames, rounding included: the bank's normals carry the rest of it.
        sigma = np.sqrt(np.maximum(np.square(np.asarray(config.noise_std, np.float64)) - 1 / 12, 0.0))
        self._noisy = bool(np.any(np.asarray(config.noise_std) > 0))
        bank_rng = np.random.default_rng(NOISE_BANK_SEED)
        bank = bank_rng.standard_normal((4 * h * w, 3) if self._noisy else (0, 3)) * sigma
        self._noise_bank = np.clip(np.rint(bank), -127, 127).astype(np.int8)  # (4 H W, 3); int8 adds fastest

        self._lit = np.empty((h, w, 3), np.float32)
        self._scene = np.empty((h, w, 3), np.uint8)  # before the lens
        self._image = np.empty((h, w, 3), np.uint8)  # after the lens
        self._drop = np.asarray(config.warmup_drop, np.float64)  # (3,)
        self._on_time_s = 0.0
        self._rng = np.random.default_rng(0)

    def reseed(self, rng: np.random.Generator) -> None:
        """At an episode reset: draw how long the sensor has been on, and restart flicker and noise.

        Takes two draws from ``rng``; the same generator state gives the same frames afterwards.
        """
        self._on_time_s = float(rng.uniform(0.0, self.config.max_on_time_s))
        self._rng = np.random.default_rng(int(rng.integers(0, 2**63 - 1)))

    @property
    def on_time_s(self) -> float:
        """How long the sensor had been on at the last reseed, s (the LEDs' warm-up); settable, so a
        twin camera can be put in this one's state (its noise draws stay its own)."""
        return self._on_time_s

    @on_time_s.setter
    def on_time_s(self, value: float) -> None:
        self._on_time_s = float(value)

    def gains(self, t_s: float) -> np.ndarray:
        """(3,) float32 R, G, B illumination relative to power-on, ``t_s`` s after the last reseed."""
        on_time_s = self._on_time_s + max(float(t_s), 0.0)
        tau = self.config.warmup_s
        warm = 1.0 - math.exp(-on_time_s / tau) if tau > 0 else 1.0
        return (1.0 - self._drop * warm).astype(np.float32)

    def background(self, base: np.ndarray) -> np.ndarray:
        """The no-contact reference a user captures at power-on, RGB uint8 (H, W, 3).

        ``base`` float32 (H, W, 3) (as in :meth:`frame`) at power-on light, with the marks and the
        lens, without noise or flicker (the median of many frames). It does not depend on
        :meth:`reseed`: as on a real bench, it grows stale while the LEDs warm up.
        """
        cv2.multiply(self._check(base, "base"), self._marks3, dst=self._lit)
        return self._lens(self._to_8bit(self._lit)).copy()

    def frame(self, base: np.ndarray, delta: np.ndarray | None, t_s: float) -> np.ndarray:
        """One camera frame, RGB uint8 (H, W, 3), ``t_s`` s of simulated time after the last reseed.

        Args:
            base: float32 (H, W, 3) noise-free background levels, as GelOptics holds them (+ 0.5).
            delta: float32 (H, W, 3) contact shading, or None for no contact.
            t_s: simulated time since the last :meth:`reseed`, for the LEDs' warm-up.
        """
        base = self._check(base, "base")
        lit = self._lit
        if delta is None:
            lit = base
        else:
            cv2.multiply(self._check(delta, "delta"), self._vig3, dst=lit)
            cv2.add(lit, base, dst=lit)
        flicker = 1.0 + self.config.flicker_fraction * float(self._rng.standard_normal())
        g = self.gains(t_s) * flicker  # (3,)
        cv2.multiply(lit, self._marks3, dst=self._lit)
        cv2.multiply(self._lit, (float(g[0]), float(g[1]), float(g[2]), 0.0), dst=self._lit)
        image = self._lens(self._to_8bit(self._lit))
        if not self._noisy:
            return image.copy()
        n = image.shape[0] * image.shape[1]
        start = int(self._rng.integers(0, self._noise_bank.shape[0] - n + 1))
        window = self._noise_bank[start:start + n].reshape(image.shape)  # (H, W, 3) int8
        op = cv2.add if self._rng.random() < 0.5 else cv2.subtract
        return op(image, window, dtype=cv2.CV_8U)  # a new array; saturates to 0..255

    def _to_8bit(self, lit: np.ndarray) -> np.ndarray:
        """``lit`` float32 (H, W, 3)'s integer part, 0..255, in the scene buffer; clamps ``lit`` at 0."""
        cv2.max(lit, 0.0, dst=lit)  # convertScaleAbs is the fastest conversion; abs is moot at >= 0
        return cv2.convertScaleAbs(lit, dst=self._scene, beta=TRUNCATE)

    def _check(self, a: np.ndarray, name: str) -> np.ndarray:
        a = np.asarray(a, dtype=np.float32)
        if a.shape != (*self._shape, 3):
            raise ValueError(f"BenchCamera: {name} must have shape {(*self._shape, 3)} (H, W, 3), got {a.shape}")
        return a

    def _lens(self, scene: np.ndarray) -> np.ndarray:
        """The image ``scene`` (H, W, 3) uint8 makes through the lens: a work buffer, valid until the next call."""
        if self._map1 is None:
            self._image[:] = scene
        else:
            cv2.remap(scene, self._map1, self._map2, cv2.INTER_LINEAR, dst=self._image,
                      borderMode=cv2.BORDER_REPLICATE)
        return self._image

    @staticmethod
    def _distortion_maps(dx: np.ndarray, dy: np.ndarray, half_diag: float,
                         k1: float) -> tuple[np.ndarray | None, np.ndarray | None]:
        """cv2.remap maps: for each output pixel, where its light comes from in the scene.

        A scene point at radius r_u appears at r_d = r_u (1 + k1 r_u^2); each output pixel (at r_d)
        needs the inverse, found by Newton's method. None, None for no distortion.
        """
        if k1 == 0:
            return None, None
        r_d = np.sqrt(dx * dx + dy * dy) / half_diag  # (H, W)
        r_u = r_d.copy()
        for _ in range(8):
            slope = 1.0 + 3.0 * k1 * r_u * r_u
            if np.any(slope <= 0.05):
                raise ConfigError(f"CameraBench.distortion_k1 = {k1} folds the image (barrel stronger than about -0.14)")
            r_u -= (r_u * (1.0 + k1 * r_u * r_u) - r_d) / slope
        scale = np.divide(r_u, r_d, out=np.ones_like(r_d), where=r_d > 0)  # (H, W)
        cx, cy = (dx.shape[1] - 1) / 2, (dx.shape[0] - 1) / 2
        map_x = (cx + dx * scale).astype(np.float32)
        map_y = (cy + dy * scale).astype(np.float32)
        return cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)  # fixed point: twice as fast to remap

    @staticmethod
    def _draw_marks(h: int, w: int, specks: int, scratches: int) -> np.ndarray:
        """(H, W, 1) float32 transmission of the gel's persistent marks, from a fixed generator.

        A dust speck of the real Mini's reference frame lets through about 88 % of the light over
        a soft disc some 2.5 px in radius: specks here are 1-3 px discs letting through 75-92 %,
        with edges about as soft as the lens blur (2 px); scratches are fainter, 1 px lines.
        """
        rng = np.random.default_rng(MARKS_SEED)
        opacity = np.zeros((h, w), np.float32)  # 1 = opaque
        for _ in range(specks):
            cx, cy, radius = rng.uniform(2, w - 2), rng.uniform(2, h - 2), rng.uniform(1.0, 3.0)
            x0, x1 = max(int(cx - radius - 2), 0), min(int(cx + radius + 3), w)
            y0, y1 = max(int(cy - radius - 2), 0), min(int(cy + radius + 3), h)
            dist = np.hypot(*np.meshgrid(np.arange(x0, x1) - cx, np.arange(y0, y1) - cy))  # (rows, cols) window
            cover = np.clip((radius + 1.0 - dist) / 2.0, 0.0, 1.0)
            np.maximum(opacity[y0:y1, x0:x1], rng.uniform(0.08, 0.25) * cover, out=opacity[y0:y1, x0:x1])
        shift = 4  # cv2's sub-pixel drawing: coordinates in 1/16 px
        one = 1 << shift
        layer = np.zeros((h, w), np.uint8)
        for _ in range(scratches):  # a tenth to a half of the width long
            x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
            length, angle = rng.uniform(0.1, 0.5) * w, rng.uniform(0, math.pi)
            x1, y1 = x0 + length * math.cos(angle), y0 + length * math.sin(angle)
            layer.fill(0)
            cv2.line(layer, (int(x0 * one), int(y0 * one)), (int(x1 * one), int(y1 * one)), 255, 1, cv2.LINE_AA, shift)
            np.maximum(opacity, layer * np.float32(rng.uniform(0.05, 0.1) / 255), out=opacity)
        return (1.0 - opacity)[..., None]
