"""Analog stick: a thumbstick on a two-axis pivot with spring return and a textured cap.

The cap is a shallow dome with a raised dot in the middle and a ring of radial ridges. A flat
gel pressed on it touches a disc around the dome's highest point, so the imprint shows
where on the cap the finger is, and the texture's offset within that disc shows how far
the stick leans. (A concave cap under a flat, rigid pad would touch only its far rim,
whose lever arm holds the stick upright; the dome lets friction deflect it, as a soft
thumb does on a real stick.) Dragging the pressed sensor deflects the stick; lifting
lets the springs centre it.

On the bench level (:class:`~tactile_studio.rig.sim.bench.StickBench`) the cap is a real
thumbstick's: flat-topped rubber with grip bumps (a centre bump and a ring of eight, which
are its contacts) and fine concentric ridges. A pressed gel grips it and drags it until the
spring or the end stop wins over friction, so a slide tilts the stick while its imprint
stays where it is; moving the imprint takes a lift, a move and a new press.
"""

from __future__ import annotations

import math

import cv2
import mujoco
import numpy as np

from tactile_studio.rig.base import Limits
from tactile_studio.rig.sim.bench import StickBench
from tactile_studio.rig.sim.tasks.base import STIFF_CONTACT, STIFF_LIMIT, PixelGrid, SimTask

MM = 1e-3


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class StickTask(SimTask):
    name = "stick"
    pivot_z_mm = 2.0
    shaft_mm = 10.0  # pivot to the underside of the cap
    cap_radius_mm = 6.0
    cap_half_height_mm = 1.5
    dome_radius_mm = 9.0  # radius of curvature of the cap's top
    # Relief only ever rises above the collision sphere, so wherever the physics touches the
    # gel the image shows contact too (the relief adds at most 0.3 mm of indentation).
    centre_dot = (0.9, 0.2)  # radius, height of the raised dot that marks the cap's centre, mm
    ridge_count = 12
    ridge_ring_mm = (2.6, 4.8)
    ridge_height_mm = 0.3
    range_deg = 22.0  # the travel of a real thumbstick
    spring_nm_per_rad = 0.05  # stiff enough that pressing a leaning stick does not tip it over
    damping_nms_per_rad = 4e-4  # about critical with the armature below
    armature_kg_m2 = 1e-6  # the spring stack's inertia; keeps the stiff spring stable at 2 ms
    reset_tilt_deg = 0.5
    table_friction = 0.8
    start_mm = (0.0, 0.0, 16.5)
    limits = Limits(x_mm=(-14.0, 14.0), y_mm=(-14.0, 14.0), z_mm=(12.5, 35.0))

    # The bench level's flat cap: grip bumps (spheres whose tops are the cap's top) and ridges.
    bump_radius_mm = 0.6
    bump_height_mm = 0.3  # how far the bumps stand above the flat top
    bump_ring_mm = 4.8
    bump_count = 8
    flat_ridge_pitch_mm = 0.8
    flat_ridge_height_mm = 0.1

    def __init__(self, bench: StickBench | None = None):
        self.bench = bench
        self.flat = bench is not None and bench.flat_cap
        if self.flat:
            self.gel_friction = (bench.cap_friction, 0.005, 0.0001)

    @property
    def gel_geoms(self) -> tuple[str, ...]:
        if self.flat:  # the cap's cylinder, its top the bumps' tops (a bump sunk past its radius has no normal)
            return ("cap",)
        return ("dome",)

    def bump_centres_mm(self) -> np.ndarray:
        """(N, 2) cap-local (u, v) of the flat cap's grip bumps: the centre and a ring (computed
        once: the relief asks for them every frame and every bed update)."""
        if getattr(self, "_bump_centres", None) is None:
            a = np.arange(self.bump_count) * 2.0 * np.pi / self.bump_count
            ring = self.bump_ring_mm * np.stack([np.cos(a), np.sin(a)], axis=1)
            self._bump_centres = np.vstack([[0.0, 0.0], ring])
            self._bump_centres.flags.writeable = False
        return self._bump_centres

    @property
    def cap_top_mm(self) -> float:
        """Height of the cap's rim above the pivot."""
        return self.shaft_mm + 2.0 * self.cap_half_height_mm

    @property
    def gel_load_area_mm2(self) -> float:
        """The whole cap pressed flat."""
        return math.pi * self.cap_radius_mm**2

    def assets_xml(self) -> str:
        return ""

    def bodies_xml(self) -> str:
        rng = math.radians(self.range_deg)
        joint = (f'type="hinge" range="{-rng} {rng}" stiffness="{self.spring_nm_per_rad}" '
                 f'damping="{self.damping_nms_per_rad}" armature="{self.armature_kg_m2}" '
                 f'{STIFF_LIMIT}')
        cap_z = (self.shaft_mm + self.cap_half_height_mm) * MM
        dome_z = (self.cap_top_mm - self.dome_radius_mm) * MM  # only its top touches the gel
        contact = f"""<geom name="dome" type="sphere" size="{self.dome_radius_mm * MM}" pos="0 0 {dome_z}" mass="0"
            friction="1.0 0.005 0.0001" {STIFF_CONTACT}
            contype="2" conaffinity="2"/>"""
        if self.flat:
            r = self.bump_radius_mm
            z = (self.cap_top_mm - r) * MM
            contact = "\n      ".join(
                f'<geom name="bump{i}" type="sphere" size="{r * MM}" pos="{u * MM} {v * MM} {z}" mass="0" '
                f'friction="{self.bench.cap_friction} 0.005 0.0001" priority="1" {STIFF_CONTACT} '
                f'contype="2" conaffinity="2"/>' for i, (u, v) in enumerate(self.bump_centres_mm()))
        return f"""
    <geom name="housing" type="cylinder" size="0.012 0.001" pos="0 0 0.001" contype="0" conaffinity="0"/>
    <body name="stick" pos="0 0 {self.pivot_z_mm * MM}">
      <joint name="tilt_x" axis="1 0 0" {joint}/>
      <joint name="tilt_y" axis="0 1 0" {joint}/>
      <geom name="shaft" type="capsule" fromto="0 0 0 0 0 {self.shaft_mm * MM}" size="0.002"
            density="1200" contype="0" conaffinity="0"/>
      <geom name="cap" type="cylinder" size="{self.cap_radius_mm * MM} {self.cap_half_height_mm * MM}"
            pos="0 0 {cap_z}" density="1200" contype="0" conaffinity="0"/>
      {contact}
    </body>"""

    def bind(self, model, data) -> None:
        self._qadr = np.array([model.joint("tilt_x").qposadr[0], model.joint("tilt_y").qposadr[0]])
        self._vadr = np.array([model.joint("tilt_x").dofadr[0], model.joint("tilt_y").dofadr[0]])

    def reset(self, world, rng: np.random.Generator) -> None:
        tilt = np.radians(rng.uniform(-self.reset_tilt_deg, self.reset_tilt_deg, size=2))
        with world.lock:
            world.data.qpos[self._qadr] = tilt
            world.data.qvel[self._vadr] = 0.0
        world.settle(0.1)

    def _rotation(self, qpos: np.ndarray) -> np.ndarray:
        ax, ay = qpos[self._qadr]
        return _rot_x(ax) @ _rot_y(ay)  # MuJoCo applies the joints in the order listed

    def object_pose(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose of the cap's top centre; the quaternion is the stick's tilt."""
        rot = self._rotation(qpos)
        top = np.array([0.0, 0.0, self.pivot_z_mm]) + rot @ np.array([0.0, 0.0, self.cap_top_mm])
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rot.ravel())
        return top, quat

    def truth_extra(self, qpos: np.ndarray) -> dict:
        return {"stick_deflection_deg": np.degrees(qpos[self._qadr])}

    def cap_relief_mm(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Height of the cap's top surface relative to its highest point, at cap-local (u, v) mm."""
        if self.flat:
            return self._flat_relief_mm(u, v)
        rho2 = u * u + v * v
        rho = np.sqrt(rho2)
        r = self.dome_radius_mm
        dome = np.sqrt(np.maximum(r * r - rho2, 0.0)) - r
        dot_r, dot_height = self.centre_dot
        dot = dot_height * np.clip(1.0 - rho2 / dot_r**2, 0.0, None) ** 0.5
        lo, hi = self.ridge_ring_mm
        radial = np.clip(np.sin(np.pi * (rho - lo) / (hi - lo)), 0.0, None) * ((rho > lo) & (rho < hi))
        angular = np.clip(np.cos(self.ridge_count * np.arctan2(v, u)), 0.0, None) ** 4
        return dome + dot + self.ridge_height_mm * radial * angular

    def _flat_relief_mm(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The flat cap: its top below the bump tops, fine concentric ridges, the bumps (the
        physics' contact spheres, so the image shows contact wherever the physics has it)."""
        rho = np.sqrt(u * u + v * v)
        out = self.flat_ridge_height_mm * np.clip(np.cos(2.0 * np.pi * rho / self.flat_ridge_pitch_mm), 0.0, None)
        out -= self.bump_height_mm
        r = self.bump_radius_mm
        centres = self.bump_centres_mm()
        # Only the nearest bump can rise above the flat top (they are 0.6 mm across, 4.8 mm
        # apart): the centre one within half the ring's radius, else the ring's nearest in angle.
        step = 2.0 * np.pi / self.bump_count
        nearest = 1 + np.rint(np.arctan2(v, u) / step).astype(int) % self.bump_count
        nearest[rho < self.bump_ring_mm / 2] = 0
        d2 = (u - centres[nearest, 0]) ** 2 + (v - centres[nearest, 1]) ** 2
        return np.maximum(out, np.sqrt(np.maximum(r * r - d2, 0.0)) - r)

    RELIEF_TABLE_MM = 0.05  # the bed field's relief table spacing (the ridges' pitch is 0.8 mm, the bumps 1.2 mm across)

    def _relief_table(self) -> np.ndarray:
        """The cap's relief sampled once over its disc every ``RELIEF_TABLE_MM`` (float32, rows with v)."""
        if getattr(self, "_relief", None) is None:
            n = int(math.ceil(self.cap_radius_mm / self.RELIEF_TABLE_MM)) + 2
            axis = (np.arange(2 * n + 1) - n) * self.RELIEF_TABLE_MM
            self._relief_origin = float(axis[0])
            self._relief = self.cap_relief_mm(axis[None, :], axis[:, None]).astype(np.float32)
        return self._relief

    def bed_field_mm(self, qpos: np.ndarray, carriage_mm: np.ndarray, grid: PixelGrid) -> np.ndarray:
        """:meth:`indentation_mm` with the relief read from a table (bilinear: within 0.02 mm of
        the drawn one): the yielding gel's bed samples it every update, the optics every frame."""
        return self._indentation(qpos, carriage_mm, grid, self._relief_from_table)

    def _relief_from_table(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        table = self._relief_table()
        step = self.RELIEF_TABLE_MM
        map_x = ((u - self._relief_origin) / step).astype(np.float32)
        map_y = ((v - self._relief_origin) / step).astype(np.float32)
        return cv2.remap(table, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def indentation_mm(self, qpos: np.ndarray, carriage_mm: np.ndarray, grid: PixelGrid) -> np.ndarray:
        return self._indentation(qpos, carriage_mm, grid, self.cap_relief_mm)

    def _indentation(self, qpos: np.ndarray, carriage_mm: np.ndarray, grid: PixelGrid, relief) -> np.ndarray:
        out = np.zeros(grid.shape, np.float32)
        rot = self._rotation(qpos)
        top, _ = self.object_pose(qpos)
        center = top - carriage_mm  # cap top centre in the sensor frame
        if center[2] <= -self.cap_radius_mm:  # far below the gel even with full tilt
            return out
        win = grid.window(center, self.cap_radius_mm)
        if win is None:
            return out
        rows, cols = win
        dx = grid.x_mm[cols][None, :] - center[0]
        dy = grid.y_mm[rows][:, None] - center[1]
        # Cap-local (u, v) of the point of the tilted apex plane under each pixel: solve the
        # 2x2 system of the rotation's horizontal block; the relief is nearly vertical.
        a = rot[:2, :2]
        inv = np.linalg.inv(a)
        u = inv[0, 0] * dx + inv[0, 1] * dy
        v = inv[1, 0] * dx + inv[1, 1] * dy
        plane_z = center[2] + rot[2, 0] * u + rot[2, 1] * v
        surface = plane_z + relief(u, v) * rot[2, 2]
        surface[np.hypot(u, v) > self.cap_radius_mm] = 0.0
        out[rows, cols] = np.maximum(surface, 0.0)
        return out
