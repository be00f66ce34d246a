"""Ball bearing: a 7 mm steel ball in a shallow bowl.

Pressed and dragged, the ball rolls between the gel and the bowl, so its contact moves
opposite to the sensor at about half the sensor's speed. Lifted off, the bowl's slope
brings it back toward the middle.

On the bench level (:class:`~tactile_studio.rig.sim.bench.BallBench`) the friction is that
of steel on silicone and on a printed bowl, with rolling resistance: a light press or a
fast drag slips, and the ball can get away from under the finger.
"""

from __future__ import annotations

import math

import numpy as np

from tactile_studio.rig.base import Limits
from tactile_studio.rig.sim.bench import BallBench
from tactile_studio.rig.sim.tasks.base import OBJECT_CONTACT, STIFF_CONTACT, PixelGrid, SimTask

MM = 1e-3


class BallTask(SimTask):
    name = "ball"
    radius_mm = 3.5  # a 7 mm bearing
    density_kg_m3 = 7800.0  # steel: 1.4 g
    bowl_radius_of_curvature_mm = 150.0  # 0.33 mm deep at 10 mm from the middle
    bowl_half_mm = 30.0
    bowl_cells = 31  # 2 mm facets: smooth enough for a 150 mm curvature, and fewer contacts
    reset_spread_mm = 1.5  # where the bowl leaves the ball: not perfectly repeatable
    table_friction = 0.8
    # MuJoCo has no rolling resistance with plain (condim 3) contacts, and condim 6 makes
    # the squeezed ball slide instead of roll; a light viscous drag lets a released ball
    # come to rest in the bowl within about a second instead of rocking forever.
    option_xml = 'viscosity="0.02"'
    start_mm = (0.0, 0.0, 8.5)
    limits = Limits(x_mm=(-14.0, 14.0), y_mm=(-14.0, 14.0), z_mm=(4.5, 30.0))

    def __init__(self, bench: BallBench | None = None):
        self.bench = bench
        if bench is not None:
            self.gel_friction, self.gel_condim = (bench.gel_friction, 0.005, bench.gel_rolling_arm_m), 6

    @property
    def gel_load_area_mm2(self) -> float:
        """The rate of a sphere sunk into a foundation, 2 pi K R d, at the layer's full 2 mm."""
        return 2.0 * math.pi * self.radius_mm * 2.0

    def assets_xml(self) -> str:
        n = self.bowl_cells
        u = np.linspace(-self.bowl_half_mm, self.bowl_half_mm, n)
        r2 = u[None, :] ** 2 + u[:, None] ** 2
        height_mm = r2 / (2.0 * self.bowl_radius_of_curvature_mm)
        self._bowl_top_mm = float(height_mm.max())
        elevation = " ".join(f"{v:.5f}" for v in (height_mm / self._bowl_top_mm).ravel())
        half = self.bowl_half_mm * MM
        return (f'<hfield name="bowl" nrow="{n}" ncol="{n}" size="{half} {half} '
                f'{self._bowl_top_mm * MM} 0.002" elevation="{elevation}"/>')

    def bodies_xml(self) -> str:
        r = self.radius_mm * MM
        bowl = 'friction="0.8 0.005 0.0001"'
        ball = 'friction="0.8 0.005 0.0001"'
        if self.bench is not None:  # priorities: each pair takes its friction from the higher one
            b = self.bench
            bowl = f'friction="{b.bowl_friction} 0.005 0.0001" priority="2"'
            ball = f'friction="{b.gel_friction} 0.005 {b.gel_rolling_arm_m}" condim="6" priority="1"'
        return f"""
    <geom name="bowl" type="hfield" hfield="bowl" pos="0 0 0" {bowl}
          {STIFF_CONTACT} contype="1" conaffinity="1"/>
    <body name="ball" pos="0 0 {r}">
      <freejoint name="ball"/>
      <geom name="ball" type="sphere" size="{r}" density="{self.density_kg_m3}"
            {ball} {STIFF_CONTACT} {OBJECT_CONTACT}/>
    </body>"""

    def bind(self, model, data) -> None:
        self._qadr = model.joint("ball").qposadr[0]
        self._vadr = model.joint("ball").dofadr[0]

    def reset(self, world, rng: np.random.Generator) -> None:
        angle = rng.uniform(0.0, 2.0 * np.pi)
        radius = self.reset_spread_mm * np.sqrt(rng.uniform())
        x, y = radius * np.cos(angle), radius * np.sin(angle)
        z = self.radius_mm + (x * x + y * y) / (2.0 * self.bowl_radius_of_curvature_mm)
        with world.lock:
            world.data.qpos[self._qadr:self._qadr + 3] = np.array([x, y, z]) * MM
            world.data.qpos[self._qadr + 3:self._qadr + 7] = (1.0, 0.0, 0.0, 0.0)
            world.data.qvel[self._vadr:self._vadr + 6] = 0.0
        world.settle(0.1)

    def object_pose(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return qpos[self._qadr:self._qadr + 3] / MM, qpos[self._qadr + 3:self._qadr + 7].copy()

    def indentation_mm(self, qpos: np.ndarray, carriage_mm: np.ndarray, grid: PixelGrid) -> np.ndarray:
        out = np.zeros(grid.shape, np.float32)
        center = self.object_pose(qpos)[0] - carriage_mm  # ball centre in the sensor frame
        r = self.radius_mm
        if center[2] + r <= 0.0:
            return out
        win = grid.window(center, r)
        if win is None:
            return out
        rows, cols = win
        dx = grid.x_mm[cols][None, :] - center[0]
        dy = grid.y_mm[rows][:, None] - center[1]
        cap = center[2] + np.sqrt(np.maximum(r * r - dx * dx - dy * dy, 0.0))
        cap[dx * dx + dy * dy >= r * r] = 0.0
        out[rows, cols] = np.maximum(cap, 0.0)
        return out
