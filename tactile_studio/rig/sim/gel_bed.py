"""The yielding level's gel: an elastic foundation on the sensor's backing, carried by a patch of tiles.

A thin elastomer layer bonded to a rigid backing is, to a first approximation, a bed of
independent springs (Johnson, *Contact Mechanics*, sec. 5.8, the "elastic foundation"): each
point of the surface is pushed back in proportion to how far it is pushed in, with the
foundation modulus ``K = E / h`` (N/mm^3), ``E = 3 G`` for an incompressible silicone of shear
modulus ``G`` and ``h`` its thickness. The model has no coupling between neighbouring points,
so the surface takes the indenter's shape exactly where it touches: the imprint the optics draw
(the object's penetration of the undeformed surface, ``SimTask.indentation_mm``) *is* the
foundation's deformation, and the physics' load is ``K`` times that same field, summed.

In MuJoCo the foundation acts through nine small spheres ("tiles") on the pad, each a soft
contact (an explicit pair with the object's contact geoms) whose force is its stiffness times the
object's depth at that point (each contact's impedance is held constant, so its force grows
linearly with the penetration, and set with its time constant from that stiffness and the
touching body's inverse mass, ``body_invweight0``: see ``TIME_CONSTANT_STEPS``). Every
``UPDATE_EVERY_S`` the bed (:class:`PatchBed`) samples the field where the object is, finds the
patch it presses, and places the tiles on that patch's quadrature points (a 3 x 3 grid along its
principal axes, scaled to its second moments of area; see ``WEIGHTS``), each with its weight of
``K`` times the patch's area. A quadrature exact for quadratic fields gives the foundation's load,
its centre and its stiffness against pressing and tilting: a die's face sunk in the layer tilts
and rolls under a drag as its edge sinks, a ball sits in a dimple that grips it around its flank,
a stick's cap is held over its whole face. Between updates the tiles stay where they were put on
the pad, so a patch the object rolls or slides off loses its load at once (contacts only push).

(Until 2026-12-25 the bed was a fixed grid of box tiles at 2-3 mm over the whole pad, one pair
each, pointed from a pool: 16-40 contacts in a press against nine, and box tiles' side walls,
which a real layer does not have, pushed a ball sideways. docs/yielding-gel.md has both.)

The gel is viscoelastic (``GelBench.relaxed_fraction`` over ``relaxation_s``): at every sample of
the field a standard linear solid. Its dashpot ``s`` follows the penetration while the object holds
it and creeps back once released; the surface there sits ``f * s`` above its rest, so the gel
pushes with ``K (d - f s)``: the load relaxes under a held press, and the gel recovers after a
lift as the optics' imprint memory does (``gel_bench.GelSurface``, the same law per pixel). Each
tile sits on the receded surface where it is placed.

Behind the layer sits its rigid backing (a stiff box ``thickness_mm`` above the surface: what
pushes through the whole layer meets acrylic), on the pad's stiff mount spring, whose force is
the load cell's reading.
"""

from __future__ import annotations

import math
from collections.abc import Callable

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
#   each push as an explicit penalty, their sum unstable at the step (a 1.4 g ball under 6-20
#   tiles was driven 0.4 mm into its bowl in one step; at 180, the nine tiles' regulariser together
#   at 20, the stick's cap went unstable). Nine tiles in parallel are stiffer against the pad than
#   one: a ball braced by its bowl reads up to 1-1.4 N above the foundation for about 10 ms of a
#   press step (docs/yielding-gel.md). A tile softer than the fastest time constant allows at that
#   impedance takes a slower time constant instead.
# - Above, MAX_IMPEDANCE, short of a hard contact.
# Why not a fixed d near 1 with the time constant following the stiffness (the bed until
# 2026-12-21): then R is far below the pad's inverse mass, the contact holds the pad to its
# reference dynamics (13-270 ms for these stiffnesses) and a press is carried by a rigid-seeming
# gel into the mount's spring: 5 N on the load cell where the foundation said 0.4.
TIME_CONSTANT_STEPS = 2  # each pair's fastest normal time constant, and its friction's, in physics steps
PAD_REGULARISER_RATIO = 20.0
MAX_IMPEDANCE = 0.995
TILE_SOLIMP = f"{MAX_IMPEDANCE} {MAX_IMPEDANCE} 0.001 0.5 2"  # dmin = dmax: the impedance is constant; set per pair
# The friction rows' impedance is the normal's with its regulariser divided by the world's
# impratio: MuJoCo's soft friction lets a gripped object creep at a rate that grows with
# 1 - d. At the bench's impratio of 10 the die rolled 2.9 degrees per mm of drag under a
# perfect-grip 4 (the gel creeping over it); at 100, 3.7.
YIELDING_IMPRATIO = 100
# The friction rows' own reference is the fastest as well (TIME_CONSTANT_STEPS), so that a gripped
# object turns with the gel instead of the gel creeping over it.
# The bed looks this far beyond contact: a patch that is only this close yet gets its tiles (the
# carriage moves at most 0.8 mm between two updates: 40 mm/s over 20 ms).
APPROACH_MM = 1.0
# Until the next update an approaching patch's tiles take this share of the stiffness of the
# whole region within APPROACH_MM (what touches first is a point or a face; the average of a
# contact area growing from nothing to that region over the approach).
APPROACH_STIFFNESS = 0.5
SAMPLE_MM = 0.5  # the field's sample spacing over the pad
# The bed follows the field this often (and at once where an object comes within reach, or an
# approaching one touches): each update samples the field, which is most of its cost.
UPDATE_EVERY_S = 0.02
# Each update samples the field this far around the last update's patch (a patch moves less than
# that in one update), and over the object's whole reach every so many updates.
WINDOW_MARGIN_MM = 2.0
FULL_WINDOW_EVERY = 5
# A tile is a small sphere resting on the surface: its contact is the object's depth at a point,
# and MuJoCo meets a sphere analytically (a box met a stick cap's cylinder by its general convex
# test: 4 us a contact).
TILE_RADIUS_MM = 0.1
# The quadrature: tiles on a 3 x 3 grid along the patch's principal axes, the weights and places
# of Gauss-Legendre's three points on each axis scaled to the patch's second moment of area
# (at +-sqrt(lambda / (2 w)), w = 5/18 the outer points' weight). It integrates any quadratic
# field over any patch exactly (the weights sum to 1; the first moments vanish; the second moments
# are the patch's) and a uniform one's fourth moments too: a flat face's load, its centre and its
# resistance to tilting; a sphere's load; and the friction spread over the patch (a ball's creep
# in its dimple, a cap's grip against twist).
_GAUSS_W = np.array([5.0, 8.0, 5.0]) / 18.0
_GAUSS_X = np.array([-1.0, 0.0, 1.0])
WEIGHTS = np.outer(_GAUSS_W, _GAUSS_W).ravel()
OFFSETS = np.stack(np.meshgrid(_GAUSS_X, _GAUSS_X, indexing="ij"), axis=-1).reshape(-1, 2)
CENTRE = 4  # the middle tile: where an approaching object is nearest
_OFFSET_LIST = OFFSETS.tolist()
OUTER_WEIGHT = _GAUSS_W[0]
# The tiles' stiffness is scaled so that their load at the update is K times the field's integral
# (where the field is not quadratic over the patch, or the object's contact geoms are not its drawn
# surface: a stick cap's cylinder at its bumps' tops), within these bounds.
SCALE_BOUNDS = (0.02, 3.0)
PARK_GEOM = "bed_park"  # where the pairs point while no object is near: a geom 1 m below the bench


def bed_xml(gel: GelBench, geoms: tuple[str, ...], friction: tuple[float, float, float], condim: int,
            timestep_s: float) -> tuple[str, str, str]:
    """MJCF of the bed: its tiles, for the pad body (the gel's surface at z = 0, its backing
    ``thickness_mm`` above); the park geom, for the world body; and a ``<contact>`` section of a
    pair per tile and object geom, parked, with the task's gel ``friction`` and ``condim``, at the
    physics' ``timestep_s``. Explicit pairs, because only a pair has a friction reference of its
    own (``solreffriction``): the tile's soft normal time constant would let its friction creep.
    :class:`PatchBed` places the tiles, points the pairs and sets their stiffness."""
    radius = TILE_RADIUS_MM * MM
    tiles = "".join(
        f'\n        <geom name="tile{i}" type="sphere" size="{radius}" pos="0 0 {radius}" '
        'mass="0" contype="0" conaffinity="0" group="3"/>' for i in range(len(WEIGHTS)))
    park = (f'<geom name="{PARK_GEOM}" type="sphere" size="0.0001" pos="0 0 -1" '
            'contype="0" conaffinity="0" group="4"/>')
    slide, torsion, roll = friction
    pairs = "".join(
        f'\n    <pair geom1="tile{i}" geom2="{PARK_GEOM}" condim="{condim}" '
        f'friction="{slide} {slide} {torsion} {roll} {roll}" solimp="{TILE_SOLIMP}" '
        f'solreffriction="{TIME_CONSTANT_STEPS * timestep_s} 1"/>'
        for i in range(len(WEIGHTS)) for _ in geoms)
    return tiles, park, f"\n  <contact>{pairs}\n  </contact>"


def _reach_radius_mm(model: mujoco.MjModel, geom: int) -> float:
    """How far from its centre a geom can touch, mm: a mesh's farthest vertex (its bounding
    sphere is loose: a d20's 13.3 mm for a 9 mm circumradius), else its bounding sphere."""
    if model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_MESH:
        mesh = model.geom_dataid[geom]
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        return float(np.linalg.norm(model.mesh_vert[start:start + count], axis=1).max()) / MM
    return float(model.geom_rbound[geom]) / MM


class PatchBed:
    """The compiled bed of one world: its tiles, the gel's dashpots, the pairs.

    Every few physics steps :meth:`update` samples the object's penetration of the undeformed
    surface (``SimTask.bed_field_mm``: the field the optics draw, a die's without its numerals'
    engraving) over the object's reach, every ``SAMPLE_MM``, advances the gel's dashpots there,
    and places the tiles on the patch the object presses (the quadrature above), each with its
    share of K times the patch's area, so that the physics' load is K times the integral of the
    field the camera shows.
    """

    def __init__(self, model: mujoco.MjModel, gel: GelBench, pad_half_mm: tuple[float, float],
                 object_body: str, object_geoms: tuple[str, ...]):
        self.gel = gel
        self.ids = np.array([model.geom(f"tile{i}").id for i in range(len(WEIGHTS))])
        assert np.all(np.diff(self.ids) == 1), "the tiles are one run of geoms"
        self._tiles = slice(int(self.ids[0]), int(self.ids[-1]) + 1)
        self._tile_list = self.ids.tolist()
        self._index = np.full(model.ngeom, -1)
        self._index[self.ids] = np.arange(len(self.ids))
        self._rest_z = float(model.geom_pos[self.ids[0], 2])
        self._geoms = np.array([model.geom(n).id for n in object_geoms])
        self._radius_mm = [_reach_radius_mm(model, g) for g in self._geoms]  # (G,)
        self._park = model.geom(PARK_GEOM).id
        self._pair_tile = np.repeat(np.arange(len(self.ids)), len(self._geoms))  # pairs are tile-major
        self._pair_geom = np.tile(self._geoms, len(self.ids))
        hx, hy = pad_half_mm
        nx, ny = round(2 * hx / SAMPLE_MM), round(2 * hy / SAMPLE_MM)
        self.grid = PixelGrid(x_mm=-hx + (np.arange(nx) + 0.5) * 2 * hx / nx,
                              y_mm=hy - (np.arange(ny) + 0.5) * 2 * hy / ny)
        self._sample_area_mm2 = (2 * hx / nx) * (2 * hy / ny)
        self._grid_first_mm = float(self.grid.x_mm[0]), float(self.grid.y_mm[0])
        self._pad = model.body("pad").id
        self.modulus = gel.foundation_modulus_n_mm3
        self.dashpot_mm = np.zeros(self.grid.shape)  # the gel's dashpots, per sample (rows with -y)
        self.tile_mm = np.zeros((len(self.ids), 2))  # where the tiles are on the pad, x, y
        self.tile_recess_mm = np.zeros(len(self.ids))  # how far each tile's surface has receded (f s)
        self.stiffness_n_per_mm = np.zeros(len(self.ids))  # each tile's
        self.parked = True
        self.approaching = False  # the tiles are placed for a patch not yet touched
        self._far = True  # no object was within reach at the last update
        self._touch_seen = False  # a tile placed for an approach was touched since the last update
        self._pending_s = 0.0  # simulated time since the last update
        self._last_near = None  # (r0, r1, c0, c1) grid samples of the last update's patch
        self._updates = 0
        self._margin = math.ceil(WINDOW_MARGIN_MM / SAMPLE_MM)
        self._tune(model, object_body)
        self._park_all(model)

    def _tune(self, model: mujoco.MjModel, object_body: str) -> None:
        """The pair's inverse mass ``A`` as MuJoCo's regulariser sees it (the touching body's and
        the pad's ``body_invweight0``), and the least impedance it may take (see
        ``PAD_REGULARISER_RATIO``)."""
        pad_inv_mass = float(model.body_invweight0[self._pad, 0])
        self._inv_mass = float(model.body_invweight0[model.body(object_body).id, 0]) + pad_inv_mass
        self.min_impedance = self._inv_mass / (self._inv_mass + PAD_REGULARISER_RATIO * pad_inv_mass)

    def reset(self, model: mujoco.MjModel) -> None:
        self.dashpot_mm[:] = 0.0
        self._pending_s, self._last_near, self._updates, self._far, self._touch_seen = 0.0, None, 0, True, False
        self._park_all(model)

    def _park_all(self, model: mujoco.MjModel) -> None:
        model.pair_geom1[:] = self.ids[self._pair_tile]
        model.pair_geom2[:] = self._park
        self.parked = True
        self.approaching = False

    # -- contacts and the field ---------------------------------------------------------------
    def depths_mm(self, data: mujoco.MjData) -> np.ndarray:
        """(Q,) how far each tile's contact surface is pushed in now, mm (0 untouched)."""
        depth = np.zeros(len(self.ids))
        n = data.ncon
        if n:
            con = data.contact
            tile = self._index[con.geom[:n]].max(axis=1)  # a tile's contact has one tile side
            hit = tile >= 0
            np.maximum.at(depth, tile[hit], -con.dist[:n][hit] / MM)
        return depth

    def relaxed_depth_mm(self) -> np.ndarray:
        """(Q,) how far each tile's surface has receded into the gel (``f * s``), mm."""
        return self.tile_recess_mm

    def _reach(self, data: mujoco.MjData) -> tuple[slice, slice] | None:
        """The samples under the object's geoms' bounding spheres, where one comes within
        ``APPROACH_MM`` of the surface; None where none does."""
        rel = (data.geom_xpos[self._geoms] - data.xpos[self._pad]) / MM  # (G, 3) on the pad
        x0 = y0 = math.inf
        x1 = y1 = -math.inf
        for (x, y, z), r in zip(rel.tolist(), self._radius_mm, strict=True):
            if z + r >= -APPROACH_MM:  # the object is below the surface (z < 0)
                x0, y0, x1, y1 = min(x0, x - r), min(y0, y - r), max(x1, x + r), max(y1, y + r)
        if x0 == math.inf:
            return None
        gx0, gy0 = self._grid_first_mm  # a regular grid: x rising from its first sample, y falling
        c0, c1 = max(0, math.ceil((x0 - gx0) / SAMPLE_MM)), min(self.grid.shape[1], math.floor((x1 - gx0) / SAMPLE_MM) + 1)
        r0, r1 = max(0, math.ceil((gy0 - y1) / SAMPLE_MM)), min(self.grid.shape[0], math.floor((gy0 - y0) / SAMPLE_MM) + 1)
        if c0 >= c1 or r0 >= r1:
            return None
        return slice(r0, r1), slice(c0, c1)

    def update(self, model: mujoco.MjModel, data: mujoco.MjData,
               indent_mm: Callable[[PixelGrid, float], np.ndarray], dt_s: float) -> None:
        """After every few physics steps (``dt_s`` of them): every ``UPDATE_EVERY_S``, advance the
        dashpots (each held where the object presses the gel's receded surface, creeping back
        elsewhere), then place the tiles on the patch and set their stiffness; sooner where an
        object comes within reach of a parked bed, or touches one placed for its approach.
        ``indent_mm(grid, lower_mm)``: the object's penetration of the undeformed surface lowered
        by ``lower_mm``."""
        self._pending_s += dt_s
        if self._pending_s < UPDATE_EVERY_S - 1e-9 and dt_s > 0:
            if self.parked:
                if not self._far or self._reach(data) is None:  # an object within reach waits for the update
                    return
            elif not (self.approaching and not self._touch_seen and self.depths_mm(data).max() > 0.0):
                return
            self._touch_seen = self.approaching  # once per approach: the field may not say touched yet
        else:
            self._touch_seen = False
        self._refresh(model, data, indent_mm, self._pending_s)
        self._pending_s = 0.0

    def _refresh(self, model: mujoco.MjModel, data: mujoco.MjData,
                 indent_mm: Callable[[PixelGrid, float], np.ndarray], dt_s: float) -> None:
        """One update over ``dt_s``: the dashpots, the patch (pressed, or else within
        ``APPROACH_MM``) and the tiles on it; the pairs parked where nothing is near."""
        f = self.gel.relaxed_fraction
        e_free = math.exp(-dt_s * (1.0 - f) / self.gel.relaxation_s)
        if f > 0 and dt_s > 0:
            self.dashpot_mm *= e_free  # creeping back; where the object holds the gel, set again below
        reach = self._reach(data)
        self._far = reach is None
        if reach is None:
            self._last_near = None
            if not self.parked:
                self._park_all(model)
            return
        rows, cols = self._window(reach)
        window = PixelGrid(x_mm=self.grid.x_mm[cols], y_mm=self.grid.y_mm[rows])
        lowered = np.asarray(indent_mm(window, APPROACH_MM), dtype=float)  # max(0, penetration + APPROACH_MM)
        pen = lowered - APPROACH_MM  # the penetration of the rest surface (-APPROACH_MM: farther)
        dash = self.dashpot_mm[rows, cols]  # a view, relaxed already
        if f > 0 and dt_s > 0:
            held = pen > f * dash / e_free  # the object presses the receded surface (as it was)
            if held.any():
                e_held = math.exp(-dt_s / self.gel.relaxation_s)
                dash[held] = pen[held] + (dash[held] / e_free - pen[held]) * e_held
        pressed = np.maximum(pen - f * dash, 0.0)  # into the receded surface
        touched = pressed > 0.0
        self.approaching = not touched.any()
        near = lowered > 0.0 if self.approaching else touched
        rn, cn = np.nonzero(near.any(axis=1))[0], np.nonzero(near.any(axis=0))[0]
        if len(rn) == 0:
            self._last_near = None
            if not self.parked:
                self._park_all(model)
            return
        self._last_near = (rows.start + rn[0], rows.start + rn[-1] + 1, cols.start + cn[0], cols.start + cn[-1] + 1)
        self._place(model, data, window, near, lowered, pressed, f * dash)

    def _window(self, reach: tuple[slice, slice]) -> tuple[slice, slice]:
        """The samples to look at: the reach, narrowed to ``WINDOW_MARGIN_MM`` around the last
        update's patch (a patch moves less than that between two), and whole every
        ``FULL_WINDOW_EVERY`` updates (what the narrowing would miss)."""
        self._updates += 1
        rows, cols = reach
        if self._last_near is None or self._updates % FULL_WINDOW_EVERY == 0:
            return rows, cols
        r0, r1, c0, c1 = self._last_near
        m = self._margin
        r0, r1 = max(rows.start, r0 - m), min(rows.stop, r1 + m)
        c0, c1 = max(cols.start, c0 - m), min(cols.stop, c1 + m)
        if r0 >= r1 or c0 >= c1:
            return rows, cols
        return slice(r0, r1), slice(c0, c1)

    def follow(self, model: mujoco.MjModel, data: mujoco.MjData,
               indent_mm: Callable[[PixelGrid, float], np.ndarray]) -> None:
        """Place the tiles now, with no time passing (after the world was put in a new state: a teleport)."""
        self._last_near = None
        self._refresh(model, data, indent_mm, 0.0)
        self._pending_s = 0.0

    def _place(self, model: mujoco.MjModel, data: mujoco.MjData, window: PixelGrid, region: np.ndarray,
               lowered: np.ndarray, pressed: np.ndarray, recess: np.ndarray) -> None:
        """Put the tiles on the quadrature points of ``region`` (samples of ``window``) and set
        their stiffness: pressed, each tile's weight of K times the region's area, scaled so that
        their load now is K times the field's integral; approaching, ``APPROACH_STIFFNESS`` of
        that, the centre tile where the object is nearest (what touches first)."""
        dA = self._sample_area_mm2
        xw, yw = window.x_mm, window.y_mm
        cols, rows = region.sum(axis=0), region.sum(axis=1)  # (W,), (H,) samples per column and row
        n = float(cols.sum())
        mx, my = float(cols @ xw) / n, float(rows @ yw) / n
        vx, vy = float(cols @ xw**2) / n - mx * mx, float(rows @ yw**2) / n - my * my
        cxy = float(yw @ region @ xw) / n - mx * my
        own = dA / 12.0  # a sample's own second moment (a square cell)
        # The principal axes of the 2 x 2 second-moment matrix: the major at theta, its moment l1.
        mean, diff = (vx + vy) / 2.0, math.hypot((vx - vy) / 2.0, cxy)
        l1, l2 = max(mean + diff, 0.0) + own, max(mean - diff, 0.0) + own
        theta = 0.5 * math.atan2(2.0 * cxy, vx - vy)
        a1, a2 = math.sqrt(l1 / (2.0 * OUTER_WEIGHT)), math.sqrt(l2 / (2.0 * OUTER_WEIGHT))
        cos, sin = math.cos(theta), math.sin(theta)
        points = [(mx + a1 * u * cos - a2 * v * sin, my + a1 * u * sin + a2 * v * cos) for u, v in _OFFSET_LIST]
        if self.approaching:
            top = int(np.argmax(np.where(region, lowered, -np.inf)))
            points[CENTRE] = float(xw[top % len(xw)]), float(yw[top // len(xw)])
        x0, y0, last_c, last_r = float(xw[0]), float(yw[0]), len(xw) - 1, len(yw) - 1
        at = [(min(max(round((y0 - y) / SAMPLE_MM), 0), last_r), min(max(round((x - x0) / SAMPLE_MM), 0), last_c))
              for x, y in points]
        self.tile_mm[:] = points
        self.tile_recess_mm[:] = [recess[r, c] for r, c in at]
        self._put_tiles(model)
        area = n * dA
        k_total = self.modulus * area
        if self.approaching:
            k_total *= APPROACH_STIFFNESS
        else:  # the tiles' depths as their contacts will see them (the object's contact geoms, not the drawing)
            at_points = float(WEIGHTS @ self._tile_depths_mm(model, data))
            if at_points > 0:
                scale = float(pressed.sum()) * dA / (area * at_points)
                k_total *= min(max(scale, SCALE_BOUNDS[0]), SCALE_BOUNDS[1])
        self.stiffness_n_per_mm[:] = WEIGHTS * k_total
        self._set_stiffness(model)

    def _put_tiles(self, model: mujoco.MjModel) -> None:
        """Move the tile geoms to :attr:`tile_mm`, each on its receded surface, and point the pairs at the object."""
        pos = model.geom_pos[self._tiles]
        pos[:, :2] = self.tile_mm * MM
        pos[:, 2] = self._rest_z + self.tile_recess_mm * MM
        model.geom_pos[self._tiles] = pos
        model.pair_geom2[:] = self._pair_geom
        self.parked = False

    def _tile_depths_mm(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """(Q,) how far the object's contact geoms are inside each tile where it now is, mm."""
        data.geom_xpos[self._tiles] = data.xpos[self._pad] + model.geom_pos[self._tiles]  # the pad only translates
        reach, geoms = APPROACH_MM * MM, self._geoms.tolist()
        depth = [-min(mujoco.mj_geomDistance(model, data, tile, g, reach, None) for g in geoms) / MM
                 for tile in self._tile_list]
        return np.maximum(depth, 0.0)

    def save_state(self, model: mujoco.MjModel) -> tuple:
        return (self.dashpot_mm.copy(), self.tile_mm.copy(), self.tile_recess_mm.copy(), self.stiffness_n_per_mm.copy(),
                self.parked, self.approaching, self._far, self._touch_seen, self._pending_s, self._last_near, self._updates)

    def load_state(self, model: mujoco.MjModel, state: tuple) -> None:
        dashpot_mm, tile_mm, recess, stiffness, parked, approaching, far, touch_seen, pending_s, last_near, updates = state
        self.dashpot_mm[:] = dashpot_mm
        self.tile_mm[:] = tile_mm
        self.tile_recess_mm[:] = recess
        self.stiffness_n_per_mm[:] = stiffness
        self._pending_s, self._last_near, self._updates, self._far, self._touch_seen = (
            pending_s, last_near, updates, far, touch_seen)
        if parked:
            self._park_all(model)
        else:
            self._put_tiles(model)
            self._set_stiffness(model)
        self.approaching = approaching

    def _set_stiffness(self, model: mujoco.MjModel) -> None:
        """Each pair's impedance and time constant from its tile's stiffness: the fastest time
        constant with ``d = 1 - 1 / (k A tc^2)``, or, for a tile too soft for that, the least
        impedance and the time constant that stiffness needs."""
        dmin = self.min_impedance
        tc = TIME_CONSTANT_STEPS * float(model.opt.timestep)
        fastest = 1.0 / ((1.0 - dmin) * tc * tc)  # the least k A the fastest time constant takes
        impedance, time_constant = [], []
        for k in self.stiffness_n_per_mm.tolist():  # a few tiles: plain floats beat numpy's per-call cost
            k_a = max(k * 1000.0, 1e-6) * self._inv_mass
            if k_a >= fastest:
                impedance.append(min(1.0 - 1.0 / (k_a * tc * tc), MAX_IMPEDANCE))
                time_constant.append(tc)
            else:
                impedance.append(dmin)
                time_constant.append(math.sqrt(1.0 / ((1.0 - dmin) * k_a)))
        d = np.repeat(impedance, len(self._geoms))  # pairs are tile-major
        model.pair_solimp[:, 0] = d
        model.pair_solimp[:, 1] = d
        model.pair_solref[:, 0] = np.repeat(time_constant, len(self._geoms))
        model.pair_solref[:, 1] = 1.0
