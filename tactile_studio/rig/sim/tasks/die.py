"""Twenty-sided die: an icosahedron with engraved numerals, tipped over by pressing and dragging.

Each face carries its numeral engraved 0.35 mm deep, so a face pressed into the gel can
be told apart by touch. Opposite faces sum to 21 as on a real d20.

On the bench level (:class:`~tactile_studio.rig.sim.bench.DieBench`) the die has a resin's
density and friction, and the table a desk's lower friction: it slips and rolls
where the ideal die tips cleanly.
"""

from __future__ import annotations

import math

import cv2
import mujoco
import numpy as np
import trimesh

from tactile_studio.rig.base import Limits
from tactile_studio.rig.sim.bench import DieBench
from tactile_studio.rig.sim.tasks.base import OBJECT_CONTACT, STIFF_CONTACT, PixelGrid, SimTask, quat_to_mat

MM = 1e-3
TEXTURE_MM_PER_PX = 0.04


def _numbering(normals: np.ndarray) -> np.ndarray:
    """Numerals 1-20 for the faces, opposite faces summing to 21."""
    numbers = np.zeros(len(normals), int)
    k = 1
    for i in range(len(normals)):
        if numbers[i]:
            continue
        j = int(np.argmin(normals @ normals[i]))  # the opposite face
        numbers[i], numbers[j] = k, 21 - k
        k += 1
    return numbers


def _numeral_mask(text: str, half_mm: float, height_mm: float) -> np.ndarray:
    """A float32 mask (1 = engraved) of ``text`` centred in a square of +-half_mm, +v up."""
    n = int(round(2 * half_mm / TEXTURE_MM_PER_PX))
    canvas = np.zeros((n, n), np.uint8)
    font = cv2.FONT_HERSHEY_DUPLEX
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, 1)
    scale = height_mm / TEXTURE_MM_PER_PX / th
    thickness = max(1, int(round(0.45 / TEXTURE_MM_PER_PX)))
    (tw, th), _ = cv2.getTextSize(text, font, scale, thickness)
    org = ((n - tw) // 2, (n + th) // 2)
    cv2.putText(canvas, text, org, font, scale, 255, thickness, cv2.LINE_AA)
    if text in ("6", "9"):  # the underline that tells 6 from 9
        y = org[1] + int(0.5 / TEXTURE_MM_PER_PX)
        cv2.line(canvas, ((n - tw) // 2, y), ((n + tw) // 2, y), 255, thickness, cv2.LINE_AA)
    return canvas.astype(np.float32) / 255.0  # row 0 is +v (image "up")


class DieTask(SimTask):
    name = "die"
    circumradius_mm = 9.0  # 18 mm across the vertices
    density_kg_m3 = 1200.0  # resin
    engrave_depth_mm = 0.35
    numeral_height_mm = 3.0
    start_face = 20  # the numeral on top after a reset
    reset_yaw_deg = 10.0
    reset_shift_mm = 1.0
    table_friction = 0.9
    start_mm = (0.0, 0.0, 16.0)
    limits = Limits(x_mm=(-14.0, 14.0), y_mm=(-14.0, 14.0), z_mm=(11.5, 40.0))

    def __init__(self, bench: DieBench | None = None):
        self.bench = bench
        self._geom_xml = f'friction="{self.table_friction} 0.005 0.0001" {STIFF_CONTACT}'
        if bench is not None:
            self.density_kg_m3 = bench.density_kg_m3
            self.table_friction = bench.table_friction
            # priorities: the die's friction for die-gel contacts, the table's for die-table ones
            self._geom_xml = f'friction="{bench.gel_friction} 0.005 0.0001" priority="1" {STIFF_CONTACT}'
            self.gel_friction = (bench.gel_friction, 0.005, 0.0001)
            self.table_contact_xml = f'priority="2" {STIFF_CONTACT}'
        mesh = trimesh.creation.icosahedron()
        self.vertices_mm = np.asarray(mesh.vertices) * self.circumradius_mm  # (12, 3)
        self.faces = np.asarray(mesh.faces)  # (20, 3)
        tri = self.vertices_mm[self.faces]  # (20, 3, 3)
        self.centroids_mm = tri.mean(axis=1)
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        flip = np.einsum("ij,ij->i", normals, self.centroids_mm) < 0
        normals[flip] *= -1
        self.normals = normals
        self.inradius_mm = float(np.linalg.norm(self.centroids_mm[0]))
        self.numbers = _numbering(normals)
        # Face-local frames: v towards the face's first vertex (the numeral's "up"), u = v x n.
        v_axis = tri[:, 0] - self.centroids_mm
        v_axis /= np.linalg.norm(v_axis, axis=1, keepdims=True)
        self.v_axes = v_axis
        self.u_axes = np.cross(v_axis, normals)
        self._half_mm = float(np.linalg.norm(tri[0, 0] - self.centroids_mm[0]))
        self.textures = [_numeral_mask(str(n), self._half_mm, self.numeral_height_mm) for n in self.numbers]

    @property
    def gel_load_area_mm2(self) -> float:
        """A face pressed flat (its neighbours slope away at 42 degrees)."""
        tri = self.vertices_mm[self.faces[0]]
        return float(np.linalg.norm(np.cross(tri[1] - tri[0], tri[2] - tri[0]))) / 2.0

    def assets_xml(self) -> str:
        verts = " ".join(f"{v:.6f}" for v in (self.vertices_mm * MM).ravel())
        faces = " ".join(str(i) for i in self.faces.ravel())
        return f'<mesh name="d20" vertex="{verts}" face="{faces}"/>'

    def bodies_xml(self) -> str:
        return f"""
    <body name="die" pos="0 0 {self.inradius_mm * MM}">
      <freejoint name="die"/>
      <geom name="die" type="mesh" mesh="d20" density="{self.density_kg_m3}"
            {self._geom_xml} {OBJECT_CONTACT}/>
    </body>"""

    def bind(self, model, data) -> None:
        self._qadr = model.joint("die").qposadr[0]
        self._vadr = model.joint("die").dofadr[0]

    def face_index(self, number: int) -> int:
        return int(np.nonzero(self.numbers == number)[0][0])

    def orientation_with_face_up(self, number: int, yaw_rad: float = 0.0) -> np.ndarray:
        """Quaternion (w, x, y, z) that puts face ``number`` on top, turned by ``yaw_rad``."""
        n = self.normals[self.face_index(number)]
        axis = np.cross(n, [0.0, 0.0, 1.0])
        s, c = np.linalg.norm(axis), float(n[2])
        if s < 1e-9:
            q_tilt = np.array([1.0, 0.0, 0.0, 0.0]) if c > 0 else np.array([0.0, 1.0, 0.0, 0.0])
        else:
            half = math.atan2(s, c) / 2.0
            q_tilt = np.concatenate([[math.cos(half)], math.sin(half) * axis / s])
        q_yaw = np.array([math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)])
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, q_yaw, q_tilt)
        return quat

    def reset(self, world, rng: np.random.Generator) -> None:
        """The thread-and-motor reset of the paper: back to the start face, a little off."""
        yaw = math.radians(rng.uniform(-self.reset_yaw_deg, self.reset_yaw_deg))
        shift = rng.uniform(-self.reset_shift_mm, self.reset_shift_mm, size=2)
        with world.lock:
            world.data.qpos[self._qadr:self._qadr + 3] = np.array([*shift, self.inradius_mm + 0.05]) * MM
            world.data.qpos[self._qadr + 3:self._qadr + 7] = self.orientation_with_face_up(self.start_face, yaw)
            world.data.qvel[self._vadr:self._vadr + 6] = 0.0
        world.settle(0.15)

    def object_pose(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return qpos[self._qadr:self._qadr + 3] / MM, qpos[self._qadr + 3:self._qadr + 7].copy()

    def top_face(self, qpos: np.ndarray) -> int:
        """The numeral whose face points most nearly up."""
        rot = quat_to_mat(self.object_pose(qpos)[1])
        return int(self.numbers[int(np.argmax(self.normals @ rot[2]))])

    def truth_extra(self, qpos: np.ndarray) -> dict:
        return {"die_top_face": self.top_face(qpos)}

    def indentation_mm(self, qpos: np.ndarray, carriage_mm: np.ndarray, grid: PixelGrid) -> np.ndarray:
        out = np.zeros(grid.shape, np.float32)
        pos, quat = self.object_pose(qpos)
        rot = quat_to_mat(quat)
        verts = (self.vertices_mm @ rot.T) + pos - carriage_mm  # sensor frame, gel at z = 0
        tri = verts[self.faces]  # (20, 3, 3)
        normals = self.normals @ rot.T
        s = grid.mm_per_px
        for f in np.nonzero((tri[:, :, 2].max(axis=1) > 0.0) & (normals[:, 2] > 0.2))[0]:
            a, b, c = tri[f]
            pushed_in = _above_gel(tri[f])[:, :2]  # only where the face is above the gel plane
            win = grid.box(pushed_in.min(axis=0) - s, pushed_in.max(axis=0) + s)
            if win is None:
                continue
            rows, cols = win
            x = grid.x_mm[cols][None, :]
            y = grid.y_mm[rows][:, None]
            # Barycentric inside test of the face's projection on the gel plane.
            den = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
            l1 = ((b[1] - c[1]) * (x - c[0]) + (c[0] - b[0]) * (y - c[1])) / den
            l2 = ((c[1] - a[1]) * (x - c[0]) + (a[0] - c[0]) * (y - c[1])) / den
            inside = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
            n = normals[f]
            centre = (a + b + c) / 3.0
            z = centre[2] - (n[0] * (x - centre[0]) + n[1] * (y - centre[1])) / n[2]
            # Face-local texture coordinates of the surface point, then the engraving.
            du, dv, dz = x - centre[0], y - centre[1], z - centre[2]
            u_ax, v_ax = rot @ self.u_axes[f], rot @ self.v_axes[f]
            u = du * u_ax[0] + dv * u_ax[1] + dz * u_ax[2]
            v = du * v_ax[0] + dv * v_ax[1] + dz * v_ax[2]
            tex = self.textures[f]
            map_x = ((u + self._half_mm) / TEXTURE_MM_PER_PX).astype(np.float32)
            map_y = ((self._half_mm - v) / TEXTURE_MM_PER_PX).astype(np.float32)
            engraved = cv2.remap(tex, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            depth = np.where(inside, z - self.engrave_depth_mm * engraved, 0.0)
            region = out[rows, cols]
            np.maximum(region, depth.astype(np.float32), out=region)
        np.maximum(out, 0.0, out=out)
        return out

    def bed_field_mm(self, qpos: np.ndarray, carriage_mm: np.ndarray, grid: PixelGrid) -> np.ndarray:
        """The die's penetration of the gel without its engraving (0.35 mm numerals), for the
        yielding gel's physics: a convex body's top is the lowest of its upward faces' planes,
        its bottom the highest of its downward ones, and it is there where top >= bottom.
        Every face at once (the drawing's face-by-face loop with the numerals costs 20x)."""
        pos, quat = self.object_pose(qpos)
        rot = quat_to_mat(quat)
        normals = self.normals @ rot.T  # (20, 3)
        points = (self.centroids_mm @ rot.T) + pos - carriage_mm  # a point on each face plane
        x, y = grid.x_mm[None, None, :], grid.y_mm[None, :, None]
        n = normals[:, :, None, None]
        up = normals[:, 2] > 1e-9
        down = normals[:, 2] < -1e-9
        heights = points[:, 2, None, None] - (n[:, 0] * (x - points[:, 0, None, None])
                                              + n[:, 1] * (y - points[:, 1, None, None])) / np.where(
                                                  np.abs(n[:, 2]) > 1e-9, n[:, 2], 1.0)
        top = heights[up].min(axis=0)
        bottom = heights[down].max(axis=0)
        return np.where(top >= bottom, np.maximum(top, 0.0), 0.0).astype(np.float32)


def _above_gel(tri: np.ndarray) -> np.ndarray:
    """The part of a triangle (3, 3) at z >= 0 (pushed into the gel): its polygon's vertices (k, 3).

    The triangle clipped by the plane z = 0: the corners above it and where its edges cross it.
    """
    out = []
    for i in range(3):
        p, q = tri[i], tri[(i + 1) % 3]
        if p[2] >= 0.0:
            out.append(p)
        if (p[2] >= 0.0) != (q[2] >= 0.0):
            t = p[2] / (p[2] - q[2])
            out.append(p + t * (q - p))
    return np.array(out)

