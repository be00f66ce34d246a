"""The bench level's gel surface as the camera sees it: a fading imprint and shear before slip.

The physics (world.py) gives the gel's spring a relaxing part (a standard linear solid:
the load relaxes and creeps). What that does to the *image*, per pixel:

- **Fading imprint.** Each point of the surface is a standard linear solid too: pushed
  in by ``d`` for a while, its dashpot follows (``ds/dt = (d - s) / tau``); released, the
  surface springs back to ``f * s`` at once and then creeps out as ``s`` decays. So an
  imprint stays visible, fading over ``relaxation_s``, after the object has left, and a
  press held still deepens nothing (the object holds the depth) but leaves more behind.
- **Shear before slip.** The tangential load that objects put on the gel drags its
  surface sideways by ``u = F h / (G A)`` (a layer of thickness ``h`` and shear modulus
  ``G`` under a contact of area ``A``), capped at ``max_shear_mm``: the imprint shifts in
  the drag's direction before anything slips.

Updated on every read with the simulated time since the previous one (the first read after
a reset: since the reset), the contact of the read taken as held over that interval: exact
for a still scene, an approximation while things move between frames.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from tactile_studio.rig.sim.bench import GelBench
from tactile_studio.rig.sim.tasks.base import CONTACT_EPS_MM


class GelSurface:
    """The imprint memory and shear of one sensor's gel. Not thread-safe (the sensor locks)."""

    def __init__(self, config: GelBench, shape_hw: tuple[int, int], mm_per_px: float):
        self.config = config
        self._mm_per_px = float(mm_per_px)
        self._dashpot = np.zeros(shape_hw, np.float32)  # s per pixel, mm
        self._shown = np.empty(shape_hw, np.float32)
        self._held = np.empty(shape_hw, np.float32)  # work buffers: fresh arrays per frame cost more than the maths
        self._pushing = np.empty(shape_hw, bool)
        self._last_t: float | None = None

    def save_state(self) -> tuple:
        """The imprint memory and its clock, for :meth:`load_state` (here or on a twin's gel)."""
        return self._dashpot.copy(), self._last_t

    def load_state(self, state: tuple) -> None:
        dashpot, last_t = state
        self._dashpot[:] = dashpot
        self._last_t = last_t

    def reset(self) -> None:
        """A rested gel (a rig reset)."""
        self._dashpot.fill(0.0)
        self._last_t = None

    def shear_mm(self, force_xy_n: np.ndarray, contact_area_mm2: float) -> np.ndarray:
        """(2,) how far the surface under the contact is dragged (x, y), mm."""
        cfg = self.config
        if contact_area_mm2 <= 0:
            return np.zeros(2)
        u = np.asarray(force_xy_n, dtype=float) * cfg.thickness_mm / (cfg.shear_modulus_mpa * max(contact_area_mm2, 1.0))
        norm = float(np.hypot(*u))
        return u * (cfg.max_shear_mm / norm) if norm > cfg.max_shear_mm else u

    def surface(self, indent_mm: np.ndarray, t_s: float, force_xy_n: np.ndarray) -> np.ndarray:
        """The indentation the camera sees, (H, W) float32 mm, given the object's ``indent_mm``
        now, the simulated time ``t_s`` and the tangential load on the gel. The result is a
        buffer, valid until the next call."""
        cfg = self.config
        f = np.float32(cfg.relaxed_fraction)
        last = 0.0 if self._last_t is None else self._last_t  # the first frame: since the reset
        dt = max(0.0, t_s - last)
        self._last_t = t_s
        area = float(np.count_nonzero(indent_mm > CONTACT_EPS_MM)) * self._mm_per_px**2
        pushed = indent_mm
        shear = self.shear_mm(force_xy_n, area)
        if area > 0 and np.any(shear != 0):
            shift = np.float32([[1, 0, shear[0] / self._mm_per_px], [0, 1, -shear[1] / self._mm_per_px]])  # rows: -y
            pushed = cv2.warpAffine(indent_mm, shift, (indent_mm.shape[1], indent_mm.shape[0]),
                                    flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        s = self._dashpot
        if dt > 0:  # the interval since the last frame, its contact taken as held throughout
            e_held = np.float32(math.exp(-dt / cfg.relaxation_s))
            e_free = np.float32(math.exp(-dt * (1.0 - cfg.relaxed_fraction) / cfg.relaxation_s))
            # held by the object (pushed > f s), the dashpot follows the depth; free, it creeps back
            held, pushing = self._held, self._pushing
            np.greater(pushed, np.multiply(s, f, out=held), out=pushing)
            np.subtract(s, pushed, out=held)
            held *= e_held
            np.add(pushed, held, out=held)  # pushed + (s - pushed) e_held
            s *= e_free
            np.copyto(s, held, where=pushing)
        shown = self._shown
        np.multiply(s, f, out=shown)  # a released surface still pushed in by f * s
        np.maximum(shown, pushed, out=shown)
        return shown
