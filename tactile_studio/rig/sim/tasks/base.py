"""What a simulated task provides: its bodies, its reset, its surface, its ground truth.

A task describes the object under the sensor. It computes the gel indentation from a
copy of the simulator state (``qpos``) so that rendering needs no lock on the physics.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from tactile_studio.rig.base import Limits

# Collision groups: objects touch the table and the gel pad; the pad never touches the table.
OBJECT_CONTACT = 'contype="3" conaffinity="3"'
# Near-rigid contacts. MuJoCo's softness is in acceleration units, so a 1.4 g ball squeezed
# at 4 N would sink ~0.3 mm into the pad with the defaults; the gel's compliance is the
# pad's spring instead (see world.py), and these keep penetrations under ~0.03 mm.
STIFF_CONTACT = 'solref="0.004 1" solimp="0.999 0.9999 0.0005"'
CONTACT_EPS_MM = 0.01  # indentation below this is not contact (well under the image noise)
STIFF_LIMIT = 'solreflimit="0.004 1" solimplimit="0.999 0.9999 0.0005"'


@dataclass(frozen=True)
class PixelGrid:
    """Sensor-frame coordinates (mm) of the pixel centres of the native image.

    Column index grows with +x, row index with -y; the origin is the image centre.
    """

    x_mm: np.ndarray  # (W,) x of each column
    y_mm: np.ndarray  # (H,) y of each row

    @property
    def shape(self) -> tuple[int, int]:
        return (self.y_mm.size, self.x_mm.size)

    @property
    def mm_per_px(self) -> float:
        return float(self.x_mm[1] - self.x_mm[0])

    def window(self, center_mm, radius_mm: float) -> tuple[slice, slice] | None:
        """Row and column slices covering a disc in the sensor frame; None if off the image."""
        cx, cy = float(center_mm[0]), float(center_mm[1])
        cols = np.nonzero(np.abs(self.x_mm - cx) <= radius_mm)[0]
        rows = np.nonzero(np.abs(self.y_mm - cy) <= radius_mm)[0]
        if cols.size == 0 or rows.size == 0:
            return None
        return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)

    def box(self, lo_mm, hi_mm) -> tuple[slice, slice] | None:
        """Row and column slices covering the rectangle ``lo_mm``..``hi_mm`` (x, y); None if off the image."""
        cols = np.nonzero((self.x_mm >= lo_mm[0]) & (self.x_mm <= hi_mm[0]))[0]
        rows = np.nonzero((self.y_mm >= lo_mm[1]) & (self.y_mm <= hi_mm[1]))[0]
        if cols.size == 0 or rows.size == 0:
            return None
        return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


class SimTask(ABC):
    """One object on the simulated bench."""

    name: str
    table_friction: float = 0.8
    option_xml: str = ""  # extra attributes of MJCF <option>
    table_contact_xml: str = STIFF_CONTACT  # the table geom's contact attributes besides friction
    # The friction (slide, torsion, roll) and condim of the object's contacts with a yielding gel
    # (its bed pairs each tile with the object's geoms explicitly); None: the pad's friction.
    gel_friction: tuple[float, float, float] | None = None
    gel_condim: int = 3
    start_mm: tuple[float, float, float]  # a safe pose just above the object
    limits: Limits

    @property
    def gel_load_area_mm2(self) -> float:
        """The most of a yielding gel the object presses at once, mm^2: K times it is the
        stiffest the gel can be against it (the contact guard sizes its sub-steps on that).
        By default the whole pad; each task gives its own."""
        return math.inf

    @abstractmethod
    def assets_xml(self) -> str:
        """MJCF ``<asset>`` content."""

    @abstractmethod
    def bodies_xml(self) -> str:
        """MJCF ``<worldbody>`` content: the object and its support."""

    @property
    def object_body(self) -> str:
        """The MJCF body that touches the gel (named as the task)."""
        return self.name

    @property
    def gel_geoms(self) -> tuple[str, ...]:
        """The MJCF geoms of the object that touch the gel (one, named as the task)."""
        return (self.name,)

    @abstractmethod
    def bind(self, model, data) -> None:
        """Look up joint and body addresses once the model is compiled."""

    @abstractmethod
    def reset(self, world, rng: np.random.Generator) -> None:
        """Put the object in its start state (the carriage is already lifted)."""

    @abstractmethod
    def indentation_mm(self, qpos: np.ndarray, carriage_mm: np.ndarray, grid: PixelGrid) -> np.ndarray:
        """(H, W) float32 gel indentation: how far the object's top surface rises above the
        undeformed gel surface at each pixel, mm (0 where it does not reach)."""

    def bed_field_mm(self, qpos: np.ndarray, carriage_mm: np.ndarray, grid: PixelGrid) -> np.ndarray:
        """The indentation a yielding gel's physics pushes back against (gel_bed.py): by
        default :meth:`indentation_mm`, the optics' own; a task may drop detail the load does
        not need (a die's engraved numerals) where drawing it is slow."""
        return self.indentation_mm(qpos, carriage_mm, grid)

    @abstractmethod
    def object_pose(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position_mm (3,), quaternion (4,) w-x-y-z) of the object frame in world coordinates."""

    def truth_extra(self, qpos: np.ndarray) -> dict:
        """Task-specific ground truth (die top face, stick deflection)."""
        return {}
