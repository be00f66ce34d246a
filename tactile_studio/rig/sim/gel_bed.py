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
explicit pair with one of the object's geoms) whose stiffness is ``K`` times the tile's area,
scaled by how much of the tile the object covers (:class:`TileBed`; each contact's impedance is
held constant, so its force grows linearly with the penetration, and set with its time constant
from that stiffness and the touching body's inverse mass, ``body_invweight0``: see
``TIME_CONSTANT_STEPS``). One contact per tile (MuJoCo's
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

MuJoCo tests every explicit pair every step (a stick's 9 grip bumps against 192 tiles are 1728
pairs, 22 ns each before any contact), and a die's mesh has a loose bounding sphere (13 mm for a
9 mm circumradius), so its narrow phase ran on most tiles. The bed therefore keeps a fixed
*pool* of pairs and, every update, points them at the (tile, geom) pairs that can meet within
the next update: the geom's bounding sphere within ``REACH_MM`` of the tile, and the object's
surface within ``REACH_MM`` below it or beside it (the field again). The rest are parked on a geom far
below the bench. A tile the object pressed without a pair would be a miss: the bed counts them
(:attr:`TileBed.missed`: the field says pressed, the tile has no pair, and MuJoCo's distance
from one of the geoms to it is negative; a stick tilted to its stop presses its cap's rim, which
is drawn but has no contact geom, so the field alone would count those), and the tests hold it
at zero.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import mujoco
import numpy as np

from tactile_studio.rig.sim.bench import GelBench
from tactile_studio.rig.sim.tasks.base import PixelGrid

MM = 1e-3
# Each pair's soft contact. At rest MuJoCo's soft contact pushes with r / ((1 - d) A tc^2) (``d``
# its impedance, ``A`` the pair's inverse mass as its regulariser R = A (1 - d) / d sees it, ``tc``
# its time constant), so a tile of stiffness k takes d = 1 - 1 / (k A tc^2) at the fastest time
# constant, twice the physics step (MuJoCo's stable minimum: it raises any shorter one to that,
# which would leave d set for a time constant the contact does not have). Two bounds on d:
# - Below, the regulariser R may not exceed PAD_REGULARISER_RATIO x the pad's inverse mass, so
#   the impedance is never below A / (A + that): more, and many contacts on one light free body
#   (a ball under 6-20 tiles) each push as an explicit penalty, their sum unstable at the step
#   (the ball was driven 0.4 mm into its bowl in one step). A tile softer than the fastest time
#   constant allows at that impedance takes a slower time constant instead.
# - Above, MAX_IMPEDANCE, short of a hard contact.
# Why not a fixed d near 1 with the time constant following the stiffness (this bed until
# 2026-12-21): then R is far below the pad's inverse mass, the contact holds the pad to its
# reference dynamics (13-270 ms for these stiffnesses) and a press is carried by a rigid-seeming
# gel into the mount's spring: 5 N on the load cell where the foundation said 0.4, and the
# stick's tiles had not reached their static force after 0.2 s.
TIME_CONSTANT_STEPS = 2  # each pair's fastest normal time constant, and its friction's, in physics steps
PAD_REGULARISER_RATIO = 20.0
MAX_IMPEDANCE = 0.995
TILE_SOLIMP = f"{MAX_IMPEDANCE} {MAX_IMPEDANCE} 0.001 0.5 2"  # dmin = dmax: the impedance is constant; set per pair
# The friction rows' impedance is the normal's with its regulariser divided by the world's
# impratio: MuJoCo's soft friction lets a gripped object creep at a rate that grows with
# 1 - d. At the bench's impratio of 10 the die rolled 2.9 degrees per mm of drag under a
# perfect-grip 4 (the gel creeping over it); at 100, 3.7 (the real gel's shear, G / h over the
# face, would lag some 0.1 of the drag, and is drawn by the optics, not in the physics).
YIELDING_IMPRATIO = 100
# The friction rows' own reference is the fastest as well (TIME_CONSTANT_STEPS), so that a gripped
# object turns with the gel instead of the gel creeping over it.
# A tile the object's surface is this close to is "near": until the next update it takes the
# coverage it would have this much deeper (more than a move's travel between two updates).
APPROACH_MM = 1.0
# A (tile, geom) pair is live while they are this close: the carriage moves at most 0.8 mm per
# update (30 mm/s peak over 20 ms), and the object's surface under a tile moves by no more than
# that again on slopes up to 45 degrees.
REACH_MM = 2.0
# The same sideways: a tile is within reach where the object's surface is within REACH_MM below
# any point within this of the tile (a cliff, as a stick cap's rim, brings no warning from below).
REACH_SIDEWAYS_MM = 1.5
PARK_GEOM = "bed_park"  # where the pool's unused pairs point: a geom 1 m below the bench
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


def pool_size(pad_half_mm: tuple[float, float], pitch_mm: float, radii_mm: list[float]) -> int:
    """How many pairs the pool needs: for each of the object's geoms (its bounding radius), the
    most tiles a disc ``REACH_MM`` wider can overlap, at most the whole bed."""
    _, (nx, ny), (px, py) = tile_grid(pad_half_mm, pitch_mm)
    total = 0
    for r in radii_mm:
        reach = 2.0 * (r + REACH_MM)
        total += min(nx, math.floor(reach / px) + 2) * min(ny, math.floor(reach / py) + 2)
    return max(1, total)


def bed_xml(gel: GelBench, pad_half_mm: tuple[float, float], pitch_mm: float, pool: int,
            friction: tuple[float, float, float], condim: int, timestep_s: float) -> tuple[str, str, str]:
    """MJCF of the tile bed: its tiles, for the pad body (the gel's surface at z = 0, its backing
    ``thickness_mm`` above); the park geom, for the world body; and a ``<contact>`` section of
    ``pool`` pairs (none: ``pool`` 0), all parked, with the task's gel ``friction`` and
    ``condim``, at the physics' ``timestep_s``. Explicit pairs, because only a pair has a friction
    reference of its own (``solreffriction``): the tile's soft normal time constant would let its
    friction creep.
    :class:`TileBed` points the pairs at tiles and geoms and sets their normal time constants."""
    centres, _, (px, py) = tile_grid(pad_half_mm, pitch_mm)
    half_h = gel.thickness_mm / 2 * MM
    tiles = "".join(
        f'\n        <geom name="tile{i}" type="box" size="{px / 2 * MM} {py / 2 * MM} {half_h}" '
        f'pos="{x * MM} {y * MM} {half_h}" mass="0" contype="0" conaffinity="0" group="3"/>'
        for i, (x, y) in enumerate(centres))
    park = (f'<geom name="{PARK_GEOM}" type="sphere" size="0.0001" pos="0 0 -1" '
            'contype="0" conaffinity="0" group="4"/>')
    slide, torsion, roll = friction
    pairs = "".join(
        f'\n    <pair geom1="tile0" geom2="{PARK_GEOM}" condim="{condim}" '
        f'friction="{slide} {slide} {torsion} {roll} {roll}" solimp="{TILE_SOLIMP}" '
        f'solreffriction="{TIME_CONSTANT_STEPS * timestep_s} 1"/>'
        for _ in range(pool))
    return tiles, park, f"\n  <contact>{pairs}\n  </contact>" if pool else ""


def _max_filter(a: np.ndarray, k: int) -> np.ndarray:
    """(H, W) the largest value within ``k`` samples of each sample in x and in y (a square;
    samples beyond the edges do not count)."""
    kernel = np.ones((2 * k + 1, 2 * k + 1), np.uint8)
    return cv2.dilate(np.ascontiguousarray(a, dtype=np.float32), kernel, borderType=cv2.BORDER_CONSTANT,
                      borderValue=-np.inf)


def _depths(distances_mm: np.ndarray) -> np.ndarray:
    """How far each tile is pushed in, mm, from its signed distance to the object (0 where apart)."""
    return np.clip(-distances_mm, 0.0, None)


class TileBed:
    """The compiled bed of one world: tile ids, their stiffness, their dashpots and the pool of pairs.

    A box tile's soft contact pushes in proportion to the *deepest* point of the object inside
    it, so a tile that a die's edge or a ball's flank only grazes would push as if the whole
    tile were pressed that deep (a die face read 1.3-1.5x, a ball 2-6x the foundation's load).
    Every few physics steps :meth:`update` therefore samples the object's penetration of the
    undeformed surface, the very field the optics draw (``SimTask.bed_field_mm``: the task's
    ``indentation_mm``, a die's without its numerals' engraving) at ``SAMPLES`` points per
    tile side, and sets each touched tile's stiffness so that its force
    is ``K`` times the integral of that field over the tile: the physics' load and the imprint
    come from one height map. The same samples say which tiles the object can reach before the
    next update, and the pool's pairs are pointed at those.
    """

    SAMPLES = 4  # field samples per tile side (0.5 mm apart at a 2 mm pitch)
    MIN_SHARE = 0.02  # a touched tile pushes with at least this share of a fully pressed one

    def __init__(self, model: mujoco.MjModel, gel: GelBench, pad_half_mm: tuple[float, float], pitch_mm: float,
                 object_body: str, object_geoms: tuple[str, ...]):
        self.gel = gel
        names = [model.geom(g).name for g in range(model.ngeom)]
        self.ids = np.array([g for g, n in enumerate(names) if n.startswith("tile")])
        self._index = np.full(model.ngeom, -1)
        self._index[self.ids] = np.arange(len(self.ids))
        self._rest_z = model.geom_pos[self.ids, 2].copy()
        self._half_mm = model.geom_size[self.ids[0]] / MM  # (3,) a tile's half sizes
        self._geoms = np.array([model.geom(n).id for n in object_geoms])
        radius_mm = model.geom_rbound[self._geoms] / MM  # (G,) their bounding spheres
        self._radius2, self._reach2 = (radius_mm**2)[:, None], ((radius_mm + REACH_MM) ** 2)[:, None]
        self._park = model.geom(PARK_GEOM).id
        hx, hy = pad_half_mm
        _, (self._nx, self._ny), (px, py) = tile_grid(pad_half_mm, pitch_mm)
        n = self.SAMPLES
        self.grid = PixelGrid(x_mm=-hx + (np.arange(self._nx * n) + 0.5) * px / n,
                              y_mm=hy - (np.arange(self._ny * n) + 0.5) * py / n)
        self._sample_area_mm2 = px * py / n**2
        self._sideways_samples = math.ceil(REACH_SIDEWAYS_MM / (min(px, py) / n))
        self._tile_at = np.arange(self._nx * self._ny).reshape(self._nx, self._ny).T[::-1]  # (ny, nx), rows with -y
        centres = tile_grid(pad_half_mm, pitch_mm)[0]
        self._column_x_mm = centres[:: self._ny, 0]  # (nx,) the tiles' x on the pad, tile i in column i // ny
        self._row_y_mm = centres[: self._ny, 1]  # (ny,) and y, in row i % ny
        self._pad = model.body("pad").id
        self.tile_area_mm2 = px * py
        self.tile_stiffness_n_per_m = gel.foundation_modulus_n_mm3 * self.tile_area_mm2 * 1000.0
        self.dashpot_mm = np.zeros(len(self.ids))
        self.share = np.ones(len(self.ids))  # each tile's stiffness, as a share of a fully pressed tile's
        self.reach = np.zeros(len(self.ids), bool)  # tiles the object's surface is within REACH_MM of
        self.live = np.zeros(len(self.ids), bool)  # tiles with a pair in the pool now
        self.missed = 0  # updates that found a tile pressed that had no pair (the tests hold it at 0)
        self._since_share_s = math.inf
        self._tune(model, object_body)
        self._park_all(model)

    def _tune(self, model: mujoco.MjModel, object_body: str) -> None:
        """The pair's inverse mass ``A`` as MuJoCo's regulariser sees it (the touching body's and
        the pad's ``body_invweight0``), and the least impedance it may take (see
        ``PAD_REGULARISER_RATIO``)."""
        pad = model.body("pad").id
        body = model.body(object_body).id
        self._inv_mass = float(model.body_invweight0[body, 0] + model.body_invweight0[pad, 0])
        self.min_impedance = self._inv_mass / (self._inv_mass + PAD_REGULARISER_RATIO * model.body_invweight0[pad, 0])

    def reset(self, model: mujoco.MjModel) -> None:
        self.dashpot_mm[:] = 0.0
        self.share[:] = 1.0
        self.reach[:] = False
        self._since_share_s = math.inf
        model.geom_pos[self.ids, 2] = self._rest_z
        self._park_all(model)

    # -- the pool ---------------------------------------------------------------------------
    def _park_all(self, model: mujoco.MjModel) -> None:
        self._wanted = None
        model.pair_geom1[:] = self.ids[0]
        model.pair_geom2[:] = self._park
        self._pair_tile = np.zeros(model.npair, int)
        self.live[:] = False
        self._set_stiffness(model)

    def _box_distances2(self, data: mujoco.MjData) -> np.ndarray:
        """(G, N) the squared distance, mm^2, from each object geom's centre to each tile's box at
        rest (the pad only translates, and its tiles form a grid: the distance splits by axis)."""
        rel = (data.geom_xpos[self._geoms] - data.xpos[self._pad]) / MM  # (G, 3) on the pad
        hx, hy, hz = self._half_mm
        gx = np.maximum(np.abs(rel[:, 0, None] - self._column_x_mm) - hx, 0.0)  # (G, nx)
        gy = np.maximum(np.abs(rel[:, 1, None] - self._row_y_mm) - hy, 0.0)  # (G, ny)
        gz = np.maximum(np.abs(rel[:, 2] - self._rest_z[0] / MM) - hz, 0.0)  # (G,)
        d2 = gx[:, :, None] ** 2 + gy[:, None, :] ** 2 + (gz**2)[:, None, None]  # (G, nx, ny): x-major, as the tiles
        return d2.reshape(len(self._geoms), -1)

    def _assign(self, model: mujoco.MjModel, data: mujoco.MjData, within: np.ndarray) -> None:
        """Point the pool at every (tile, geom) ``within`` reach (G, N) whose tile is within reach
        of the object's surface; park the rest."""
        wanted = within & self.reach[None]
        if self._wanted is not None and np.array_equal(wanted, self._wanted):
            return  # the pool points there already
        self._wanted = wanted
        g, t = np.nonzero(wanted)
        if len(t) > model.npair:  # cannot happen with pool_size's count; keep the nearest tiles' pairs
            keep = np.argsort(np.linalg.norm(data.geom_xpos[self._geoms[g]] - data.geom_xpos[self.ids[t]], axis=1),
                              kind="stable")[: model.npair]
            g, t = g[np.sort(keep)], t[np.sort(keep)]
        k = len(t)
        model.pair_geom1[:k] = self.ids[t]
        model.pair_geom2[:k] = self._geoms[g]
        model.pair_geom1[k:] = self.ids[0]
        model.pair_geom2[k:] = self._park
        self._pair_tile[:k] = t
        self._pair_tile[k:] = 0
        self.live[:] = False
        self.live[t] = True

    # -- contacts and the field ---------------------------------------------------------------
    def distances_mm(self, data: mujoco.MjData) -> np.ndarray:
        """(N,) each tile's signed distance to the object, mm: negative where pushed in; ``inf``
        where it has no contact."""
        gap = np.full(len(self.ids), np.inf)
        n = data.ncon
        if n:
            con = data.contact
            tile = self._index[con.geom[:n]].max(axis=1)  # a tile's contact has one tile side
            hit = tile >= 0
            np.minimum.at(gap, tile[hit], con.dist[:n][hit] / MM)
        return gap

    def depths_mm(self, data: mujoco.MjData) -> np.ndarray:
        """(N,) how far each tile's contact surface is pushed in now, mm (0 untouched)."""
        return _depths(self.distances_mm(data))

    def _follow_field(self, model: mujoco.MjModel, data: mujoco.MjData, candidates: np.ndarray,
                      overlapped: np.ndarray, touched: np.ndarray, depth: np.ndarray,
                      lowered_mm: Callable[[PixelGrid, float], np.ndarray]) -> None:
        """Sample the field, lowered by ``REACH_MM``, over the box of candidate tiles (the object's
        penetration is zero away from them): which tiles are within reach, and each near tile's
        share: touched, K x the field's integral over its fully pressed force; only near (within
        ``APPROACH_MM``), its coverage that much deeper. The field lowered by ``L`` is
        ``max(0, h + L)`` of the object's height ``h`` above the surface, so one sample serves
        every lowering. ``overlapped`` (G, N): which geoms' bounding spheres are over which tiles."""
        n, f = self.SAMPLES, self.gel.relaxed_fraction
        ix, iy = np.divmod(np.nonzero(candidates)[0], self._ny)  # tile order is x-major
        r0, r1 = self._ny - 1 - iy.max(), self._ny - iy.min()  # tile rows run with -y, as the image's
        c0, c1 = ix.min(), ix.max() + 1
        tiles = self._tile_at[r0:r1, c0:c1].ravel()
        window = PixelGrid(x_mm=self.grid.x_mm[c0 * n:c1 * n], y_mm=self.grid.y_mm[r0 * n:r1 * n])
        reach = np.asarray(lowered_mm(window, REACH_MM), dtype=float)  # (rows * n, cols * n)
        near_top = _max_filter(reach, self._sideways_samples)
        near_top = near_top.reshape(r1 - r0, n, c1 - c0, n).max(axis=(1, 3)).ravel()  # (T,)
        reach = reach.reshape(r1 - r0, n, c1 - c0, n).transpose(0, 2, 1, 3).reshape(len(tiles), n * n)  # per tile
        top = reach.max(axis=1)  # (T,) the object's highest point under each tile, lowered by REACH_MM
        pressed = top > REACH_MM  # the object's surface above the undeformed gel's
        for tile in tiles[pressed & ~self.live[tiles] & overlapped.any(axis=0)[tiles]]:
            geoms = self._geoms[overlapped[:, tile]]  # a miss if one of them is inside the tile
            if min(mujoco.mj_geomDistance(model, data, self.ids[tile], g, MM, None) for g in geoms) < 0:
                self.missed += 1
        self.reach[:] = False
        self.reach[tiles] = near_top > 0.0
        self.share[:] = 1.0
        sel = (top > REACH_MM - APPROACH_MM) | touched[tiles]  # within APPROACH_MM, or touched
        hit = tiles[sel]
        if len(hit) == 0:
            return
        samples = reach[sel]  # (H, n * n)
        # Touched: K x the integral of the penetration of the tile's (recessed) surface.
        recess = (f * self.dashpot_mm[hit])[:, None]
        load = np.maximum(samples - REACH_MM - recess, 0.0).sum(axis=1) * (
            self._sample_area_mm2 * self.gel.foundation_modulus_n_mm3)  # N
        full = self.tile_stiffness_n_per_m / 1000.0 * depth[hit]  # N: the tile fully pressed this deep
        # Only near: the share of the tile covered APPROACH_MM deeper.
        deeper = np.maximum(samples - (REACH_MM - APPROACH_MM), 0.0)
        coverage = deeper.sum(axis=1) / (n * n * np.maximum(top[sel] - (REACH_MM - APPROACH_MM), 1e-9))
        share = np.where(touched[hit], load / np.maximum(full, 1e-12), coverage)
        self.share[hit] = np.clip(share, self.MIN_SHARE, 1.0)

    def update(self, model: mujoco.MjModel, data: mujoco.MjData,
               indent_mm: Callable[[PixelGrid, float], np.ndarray], dt_s: float) -> None:
        """Every few physics steps: advance each tile's dashpot by ``dt_s`` (its contact held
        over it), move its surface, follow the field (each tile's reach and stiffness) and point
        the pool at the pairs within reach. ``indent_mm(grid, lower_mm)``: the object's
        penetration of the undeformed surface lowered by ``lower_mm``, sampled only where an
        object geom's bounding sphere is within reach.

        A touched tile pushes with K times the field's integral over it; a tile the object
        only nears takes the share it would have ``APPROACH_MM`` deeper, so that it does not
        push as a fully pressed tile in the steps before the next update."""
        gel = self.gel
        f = gel.relaxed_fraction
        s = self.dashpot_mm
        dist = self.distances_mm(data)
        depth = _depths(dist)
        touched = dist < 0
        self._since_share_s += dt_s
        self._refresh(model, data, indent_mm, touched, depth)
        if f > 0:
            pushed = depth + f * s  # the depth below the rest surface, where touched
            e_held = math.exp(-dt_s / gel.relaxation_s)
            e_free = math.exp(-dt_s * (1.0 - f) / gel.relaxation_s)
            s[:] = np.where(touched, pushed + (s - pushed) * e_held, s * e_free)
            model.geom_pos[self.ids, 2] = self._rest_z + f * s * MM

    def follow(self, model: mujoco.MjModel, data: mujoco.MjData,
               indent_mm: Callable[[PixelGrid, float], np.ndarray]) -> None:
        """Follow the field and point the pool now, with no time passing (after the world was
        put in a new state: a teleport)."""
        self._since_share_s = math.inf
        dist = self.distances_mm(data)
        self._refresh(model, data, indent_mm, dist < 0, _depths(dist))

    def _refresh(self, model: mujoco.MjModel, data: mujoco.MjData,
                 indent_mm: Callable[[PixelGrid, float], np.ndarray], touched: np.ndarray, depth: np.ndarray) -> None:
        d2 = self._box_distances2(data)
        within = d2 <= self._reach2  # (G, N) bounding spheres within reach of tiles
        candidates = within.any(axis=0)
        if not np.any(candidates):
            if self.live.any() or self.share.min() < 1.0:
                self.reach[:] = False
                self.share[:] = 1.0
                self._park_all(model)
            return
        if self._since_share_s >= SHARE_EVERY_S - 1e-9 or np.any(touched & (self.share == 1.0)):
            self._since_share_s = 0.0
            overlapped = d2 <= self._radius2  # (G, N) bounding spheres over tiles
            self._follow_field(model, data, candidates, overlapped, touched, depth, indent_mm)
        self._assign(model, data, within)
        self._set_stiffness(model)

    def relaxed_depth_mm(self) -> np.ndarray:
        """(N,) how far each tile's surface has receded into the gel (``f * s``), mm."""
        return self.gel.relaxed_fraction * self.dashpot_mm

    def save_state(self, model: mujoco.MjModel) -> tuple:
        return (self.dashpot_mm.copy(), self.share.copy(), self.reach.copy(), self.live.copy(), self._since_share_s,
                model.pair_geom1.copy(), model.pair_geom2.copy(), self._pair_tile.copy())

    def load_state(self, model: mujoco.MjModel, state: tuple) -> None:
        dashpot_mm, share, reach, live, since_share_s, geom1, geom2, pair_tile = state
        self.dashpot_mm[:] = dashpot_mm
        self.share[:] = share
        self.reach[:] = reach
        self.live[:] = live
        self._since_share_s = since_share_s
        model.pair_geom1[:] = geom1
        model.pair_geom2[:] = geom2
        self._pair_tile = pair_tile.copy()
        self._wanted = None
        model.geom_pos[self.ids, 2] = self._rest_z + self.gel.relaxed_fraction * self.dashpot_mm * MM
        self._set_stiffness(model)

    def _set_stiffness(self, model: mujoco.MjModel) -> None:
        """Each pair's impedance and time constant from its tile's stiffness (``share * k``): the
        fastest time constant with ``d = 1 - 1 / (k A tc^2)``, or, for a tile too soft for
        that, the least impedance and the time constant that stiffness needs."""
        k_a = self.share[self._pair_tile] * (self.tile_stiffness_n_per_m * self._inv_mass)
        dmin = self.min_impedance
        tc = TIME_CONSTANT_STEPS * model.opt.timestep
        fast = k_a * tc**2 >= 1.0 / (1.0 - dmin)
        d = np.where(fast, np.minimum(1.0 - 1.0 / (k_a * tc**2), MAX_IMPEDANCE), dmin)
        model.pair_solimp[:, 0] = d
        model.pair_solimp[:, 1] = d
        model.pair_solref[:, 0] = np.where(fast, tc, np.sqrt(1.0 / ((1.0 - dmin) * k_a)))
        model.pair_solref[:, 1] = 1.0
