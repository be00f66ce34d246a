"""The yielding level's gel: an elastic foundation of tiles on the sensor's backing.

A thin elastomer layer bonded to a rigid backing is, to a first approximation, a bed of
independent springs (Johnson, *Contact Mechanics*, sec. 5.8, the "elastic foundation"): each
point of the surface is pushed back in proportion to how far it is pushed in, with the
foundation modulus ``K = E / h`` (N/mm^3), ``E = 3 G`` for an incompressible silicone of shear
modulus ``G`` and ``h`` its thickness. The model has no coupling between neighbouring points,
so the surface takes the indenter's shape exactly where it touches: the imprint the optics draw
(the object's penetration of the undeformed surface, ``SimTask.indentation_mm``) *is* the
foundation's deformation, and the physics' load is ``K`` times that same field, summed.

In MuJoCo the bed is a grid of box geoms ("tiles") fixed to the pad, each a soft contact (an
explicit pair with each of the object's geoms) whose stiffness is ``K`` times the tile's area,
scaled by how much of the tile the object covers (:class:`TileBed`; the impedance held constant, so the force grows
linearly with the penetration; the time constant of each contact follows from that stiffness
and the touching body's inverse mass, ``body_invweight0``). One contact per tile (MuJoCo's
multi-point convex collision is switched off), so a tile's force is ``K`` x area x its depth. A
die pressed into the bed therefore sinks its edges and can tilt; a ball sits in a dimple whose
rim tiles push it sideways as the pad moves; a flat cap is held by many tiles at once.

The gel is viscoelastic (``GelBench.relaxed_fraction`` over ``relaxation_s``): each tile is a
standard linear solid. Its dashpot ``s`` follows the tile's depth while an object holds it,
and creeps back once released; the tile's contact surface sits ``f * s`` above the rest
surface, so the tile pushes with ``K A (d - f s)``: the load relaxes under a held press, and a
tile recovers after a lift as the optics' imprint memory does (``gel_bench.GelSurface``, the
same law per pixel).

Behind the tiles sits the gel's rigid backing (a stiff box ``thickness_mm`` above the surface:
what pushes through the whole layer meets acrylic), on the pad's stiff mount spring, whose
force is the load cell's reading.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from tactile_studio.rig.sim.bench import GelBench
from tactile_studio.rig.sim.tasks.base import PixelGrid

MM = 1e-3
# Constant impedance: the soft contact's force is linear in its depth from the first micron on.
TILE_IMPEDANCE = 0.99
TILE_SOLIMP = f"{TILE_IMPEDANCE} {TILE_IMPEDANCE} 0.001 0.5 2"
# The friction rows' own reference: twice the physics step (MuJoCo's stable minimum), so that
# a gripped object turns with the gel instead of the gel creeping over it.
FRICTION_TIME_CONSTANT_S = 0.004
# Tiles report objects this close as inactive contacts (MuJoCo detects within margin + gap, and a
# contact acts within the margin: here 0, no force until they touch), so the bed knows which tiles
# are about to be pressed: more than a move's travel between two updates of their stiffness.
APPROACH_MM = 1.0
# How often, at most, the tiles' stiffness follows the field (sampling it is most of the bed's
# update); a tile touched with no share of its own yet is set at once. Slower (40 ms) left the
# stiffness stale during a press: the guard met transients and a stick pressed 0.1 mm short.
SHARE_EVERY_S = 0.02


def tile_grid(pad_half_mm: tuple[float, float], pitch_mm: float) -> tuple[np.ndarray, tuple[int, int], tuple[float, float]]:
    """The tiles' centres (N, 2) in mm on the pad (x-major), their counts in x and y, and the
    actual pitch in x and y (the pad's size divided into whole tiles nearest ``pitch_mm``)."""
    hx, hy = pad_half_mm
    nx, ny = max(1, round(2 * hx / pitch_mm)), max(1, round(2 * hy / pitch_mm))
    px, py = 2 * hx / nx, 2 * hy / ny
    cx = -hx + (np.arange(nx) + 0.5) * px
    cy = -hy + (np.arange(ny) + 0.5) * py
    centres = np.stack(np.meshgrid(cx, cy, indexing="ij"), axis=-1).reshape(-1, 2)
    return centres, (nx, ny), (px, py)


def bed_xml(gel: GelBench, pad_half_mm: tuple[float, float], pitch_mm: float, touching: tuple[str, ...],
            friction: tuple[float, float, float], condim: int) -> tuple[str, str]:
    """MJCF of the tile bed: its geoms, for the pad body (the gel's surface at z = 0, its backing
    ``thickness_mm`` above), and a ``<contact>`` section pairing every tile with every geom in
    ``touching`` (the object's geoms that meet the gel), with the task's gel ``friction`` and
    ``condim``. Explicit pairs, because only a pair has a friction reference of its own
    (``solreffriction``): the tile's soft normal time constant would let its friction creep.
    The pairs' normal time constants are set after compiling (:class:`TileBed`)."""
    centres, _, (px, py) = tile_grid(pad_half_mm, pitch_mm)
    half_h = gel.thickness_mm / 2 * MM
    tiles = "".join(
        f'\n        <geom name="tile{i}" type="box" size="{px / 2 * MM} {py / 2 * MM} {half_h}" '
        f'pos="{x * MM} {y * MM} {half_h}" mass="0" contype="0" conaffinity="0" group="3"/>'
        for i, (x, y) in enumerate(centres))
    slide, torsion, roll = friction
    pairs = "".join(
        f'\n    <pair geom1="tile{i}" geom2="{name}" condim="{condim}" '
        f'friction="{slide} {slide} {torsion} {roll} {roll}" solimp="{TILE_SOLIMP}" '
        f'solreffriction="{FRICTION_TIME_CONSTANT_S} 1" gap="{APPROACH_MM * MM}"/>'
        for i in range(len(centres)) for name in touching)
    return tiles, f"\n  <contact>{pairs}\n  </contact>"


def _depths(distances_mm: np.ndarray) -> np.ndarray:
    """How far each tile is pushed in, mm, from its signed distance to the object (0 where apart)."""
    return np.clip(-distances_mm, 0.0, None)


class TileBed:
    """The compiled bed of one world: tile ids, their stiffness and their dashpots.

    A box tile's soft contact pushes in proportion to the *deepest* point of the object inside
    it, so a tile that a die's edge or a ball's flank only grazes would push as if the whole
    tile were pressed that deep (a die face read 1.3-1.5x, a ball 2-6x the foundation's load).
    Every few physics steps :meth:`update` therefore samples the object's penetration of the
    undeformed surface, the very field the optics draw (``SimTask.bed_field_mm``: the task's
    ``indentation_mm``, a die's without its numerals' engraving) at ``SAMPLES`` points per
    tile side, and sets each touched tile's stiffness so that its force
    is ``K`` times the integral of that field over the tile: the physics' load and the imprint
    come from one height map.
    """

    SAMPLES = 4  # field samples per tile side (0.5 mm apart at a 2 mm pitch)
    MIN_SHARE = 0.02  # a touched tile pushes with at least this share of a fully pressed one

    def __init__(self, model: mujoco.MjModel, gel: GelBench, pad_half_mm: tuple[float, float], pitch_mm: float,
                 object_body: str):
        self.gel = gel
        names = [model.geom(g).name for g in range(model.ngeom)]
        self.ids = np.array([g for g, n in enumerate(names) if n.startswith("tile")])
        self._index = np.full(model.ngeom, -1)
        self._index[self.ids] = np.arange(len(self.ids))
        self._rest_z = model.geom_pos[self.ids, 2].copy()
        self._pair_tile = np.maximum(self._index[model.pair_geom1], self._index[model.pair_geom2])  # each pair's tile
        hx, hy = pad_half_mm
        _, (self._nx, self._ny), (px, py) = tile_grid(pad_half_mm, pitch_mm)
        n = self.SAMPLES
        self.grid = PixelGrid(x_mm=-hx + (np.arange(self._nx * n) + 0.5) * px / n,
                              y_mm=hy - (np.arange(self._ny * n) + 0.5) * py / n)
        self._sample_area_mm2 = px * py / n**2
        self._tile_at = np.arange(self._nx * self._ny).reshape(self._nx, self._ny).T[::-1]  # (ny, nx), rows with -y
        self.tile_area_mm2 = px * py
        self.tile_stiffness_n_per_m = gel.foundation_modulus_n_mm3 * self.tile_area_mm2 * 1000.0
        self.dashpot_mm = np.zeros(len(self.ids))
        self.share = np.ones(len(self.ids))  # each tile's stiffness, as a share of a fully pressed tile's
        self._since_share_s = math.inf
        self._tune(model, object_body)

    def _tune(self, model: mujoco.MjModel, object_body: str) -> None:
        """Each tile's contact time constant from its stiffness. At rest, MuJoCo's soft contact
        pushes with ``f = k_ref r / R``, its regulariser ``R = A (1 - d) / d`` (``A``: the pair's
        inverse mass, the touching body's and the pad's ``body_invweight0``), so a force per depth
        ``k`` needs ``k_ref = k A (1 - d) / d``, and ``k_ref = 1 / tc^2`` at unit damping ratio
        gives ``tc = sqrt(d / ((1 - d) k A))``."""
        pad = model.body("pad").id
        body = model.body(object_body).id
        inv_mass = float(model.body_invweight0[body, 0] + model.body_invweight0[pad, 0])
        d = TILE_IMPEDANCE
        tc = math.sqrt(d / ((1.0 - d) * self.tile_stiffness_n_per_m * inv_mass))
        model.pair_solref[:] = [tc, 1.0]
        self.time_constant_s = tc

    def reset(self, model: mujoco.MjModel) -> None:
        self.dashpot_mm[:] = 0.0
        self.share[:] = 1.0
        self._since_share_s = math.inf
        model.geom_pos[self.ids, 2] = self._rest_z
        self._set_stiffness(model)

    def distances_mm(self, data: mujoco.MjData) -> np.ndarray:
        """(N,) each tile's signed distance to the object, mm: negative where pushed in, up to
        ``APPROACH_MM`` where the object is near; ``inf`` where it is farther."""
        gap = np.full(len(self.ids), np.inf)
        n = data.ncon
        if n:
            con = data.contact
            geoms = con.geom[:n]
            dist = con.dist[:n] / MM
            for side in (0, 1):
                tile = self._index[geoms[:, side]]
                hit = tile >= 0
                if np.any(hit):
                    np.minimum.at(gap, tile[hit], dist[hit])
        return gap

    def depths_mm(self, data: mujoco.MjData) -> np.ndarray:
        """(N,) how far each tile's contact surface is pushed in now, mm (0 untouched)."""
        return _depths(self.distances_mm(data))

    def _follow_field(self, near: np.ndarray, touched: np.ndarray, depth: np.ndarray,
                      lowered_mm: Callable[[PixelGrid], np.ndarray]) -> None:
        """Each near tile's share from the field over the box of near tiles (the object's
        penetration is zero away from them): touched, K x the field's integral over its
        fully pressed force; only near, its coverage ``APPROACH_MM`` deeper."""
        n, m, f = self.SAMPLES, APPROACH_MM, self.gel.relaxed_fraction
        ix, iy = np.divmod(np.nonzero(near)[0], self._ny)  # tile order is x-major
        r0, r1 = self._ny - 1 - iy.max(), self._ny - iy.min()  # tile rows run with -y, as the image's
        c0, c1 = ix.min(), ix.max() + 1
        tiles = self._tile_at[r0:r1, c0:c1]
        window = PixelGrid(x_mm=self.grid.x_mm[c0 * n:c1 * n], y_mm=self.grid.y_mm[r0 * n:r1 * n])
        field = np.asarray(lowered_mm(window), dtype=float).reshape(r1 - r0, n, c1 - c0, n)
        recess = (f * self.dashpot_mm)[tiles][:, None, :, None]
        load = np.maximum(0.0, field - m - recess).sum(axis=(1, 3)).ravel()
        load *= self._sample_area_mm2 * self.gel.foundation_modulus_n_mm3  # N: K x the field's integral
        coverage = (field.sum(axis=(1, 3)) / (n * n * np.maximum(field.max(axis=(1, 3)), 1e-9))).ravel()
        t = tiles.ravel()
        full = self.tile_stiffness_n_per_m / 1000.0 * np.where(touched[t], depth[t], 1.0)  # N: fully pressed
        share = np.clip(np.where(touched[t], load / full, coverage), self.MIN_SHARE, 1.0)
        self.share[:] = 1.0
        self.share[t] = np.where(near[t], share, 1.0)

    def update(self, model: mujoco.MjModel, data: mujoco.MjData,
               indent_mm: Callable[[PixelGrid, float], np.ndarray], dt_s: float) -> None:
        """Every few physics steps: advance each tile's dashpot by ``dt_s`` (its contact held
        over it), move its surface, and set the stiffness of each tile that the object touches
        or nears from its penetration field. ``indent_mm(grid, lower_mm)``: the object's
        penetration of the undeformed surface lowered by ``lower_mm``, sampled only while the
        object is within ``APPROACH_MM`` of the bed.

        A touched tile pushes with K times the field's integral over it; a tile the object
        only nears takes the share it would have ``APPROACH_MM`` deeper, so that it does not
        push as a fully pressed tile in the steps before the next update."""
        gel = self.gel
        f = gel.relaxed_fraction
        s = self.dashpot_mm
        dist = self.distances_mm(data)
        depth = _depths(dist)
        touched = dist < 0
        near = np.isfinite(dist)
        self._since_share_s += dt_s
        if np.any(near) and (self._since_share_s >= SHARE_EVERY_S - 1e-9 or np.any(touched & (self.share == 1.0))):
            self._since_share_s = 0.0
            self._follow_field(near, touched, depth, lambda grid: indent_mm(grid, APPROACH_MM))
            self._set_stiffness(model)
        elif not np.any(near) and self.share.min() < 1.0:
            self.share[:] = 1.0
            self._set_stiffness(model)
        if f > 0:
            pushed = depth + f * s  # the depth below the rest surface, where touched
            e_held = math.exp(-dt_s / gel.relaxation_s)
            e_free = math.exp(-dt_s * (1.0 - f) / gel.relaxation_s)
            s[:] = np.where(touched, pushed + (s - pushed) * e_held, s * e_free)
            model.geom_pos[self.ids, 2] = self._rest_z + f * s * MM

    def relaxed_depth_mm(self) -> np.ndarray:
        """(N,) how far each tile's surface has receded into the gel (``f * s``), mm."""
        return self.gel.relaxed_fraction * self.dashpot_mm

    def save_state(self) -> tuple:
        return self.dashpot_mm.copy(), self.share.copy()

    def load_state(self, model: mujoco.MjModel, state: tuple) -> None:
        dashpot_mm, share = state
        self.dashpot_mm[:] = dashpot_mm
        self.share[:] = share
        model.geom_pos[self.ids, 2] = self._rest_z + self.gel.relaxed_fraction * self.dashpot_mm * MM
        self._set_stiffness(model)

    def _set_stiffness(self, model: mujoco.MjModel) -> None:
        """Each pair's time constant from its tile's share (a stiffness ``share * k`` needs
        ``tc / sqrt(share)``)."""
        model.pair_solref[:, 0] = self.time_constant_s / np.sqrt(self.share[self._pair_tile])
