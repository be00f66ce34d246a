"""Can a drag tip the d20 under a yielding gel? The statics of issue 24, before any simulation.

The gel is an elastic foundation (Johnson, *Contact Mechanics*, sec. 5.8: a thin layer on a
rigid backing, each point pushed back in proportion to how far it is pressed in, here
``K = E / h`` with E = 3 G = 0.3 MPa and h = 2 mm from ``rig/sim/bench.py``: 0.15 N/mm^3). The
carriage holds its height; the die starts flat on the mat, pressed ``--press`` mm into the
gel, and is turned quasi-statically about a bottom edge (a drag straight at that edge) or a
bottom vertex (a drag straight at that vertex) until its centre of mass is over the pivot.
At each angle the gel's pressure on every part of the die above the gel's rest surface
(faces sampled on a fine grid) gives the normal load and the moment that resists the turn;
the drag that holds the angle is that moment over the height of the pressure's centre.
Tipping goes on only while that drag is within both frictions (gel on die 0.8, mat 0.6 on
the load plus the die's weight): the printed "friction use" is its largest share (over 1:
the die slides before it tips). Also printed: the largest load (the guard stops at 6 N) and
the deepest point of the die in the gel (the gel is 2 mm thick).

Usage (from the repository root)::

    python benchmarks/die_tip_statics.py [--press 1.0] [--modulus-n-mm3 0.15]
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from tactile_studio.rig.sim.tasks.die import DieTask

MU_GEL, MU_MAT, DIE_MASS_KG = 0.8, 0.6, 0.0022  # rig/sim/bench.py: DieBench


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    k = _skew(axis / np.linalg.norm(axis))
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * k @ k


def die_on_a_face(samples_per_edge: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (12, 3), surface samples (n, 3), their areas (n,)), mm: the die on a face, z up from the mat."""
    die = DieTask()
    down = die.normals[0]
    axis = np.cross(down, [0.0, 0.0, -1.0])
    rot = _rotation(axis, math.acos(float(np.clip(-down[2], -1, 1)))) if np.linalg.norm(axis) > 1e-12 else np.eye(3)
    verts = die.vertices_mm @ rot.T
    verts[:, 2] -= verts[:, 2].min()
    n = samples_per_edge
    uv = np.array([((i + 1 / 3) / n, (j + 1 / 3) / n) for i in range(n) for j in range(n - i)])
    points, areas = [], []
    for face in die.faces:
        a, b, c = verts[face]
        points.append(a + uv[:, :1] * (b - a) + uv[:, 1:] * (c - a))
        areas.append(np.full(len(uv), np.linalg.norm(np.cross(b - a, c - a)) / 2 / (n * n)))
    return verts, np.concatenate(points), np.concatenate(areas)


def tip(verts, points, areas, pivot: np.ndarray, outward: np.ndarray, *, press_mm: float, k_n_mm3: float) -> dict:
    """Turn the die about a horizontal axis through ``pivot`` (perpendicular to ``outward``, the
    drag's direction) until its centre of mass is over the pivot; the worst step."""
    com0 = verts.mean(axis=0)
    gel_z = verts[:, 2].max() - press_mm  # the gel's rest surface: the carriage holds its height
    axis = np.cross([0.0, 0.0, 1.0], outward)
    weight = DIE_MASS_KG * 9.81
    worst = {"friction_use": 0.0, "load_n": 0.0, "depth_mm": 0.0, "angle_deg": 0.0}
    worst["angle_deg"] = None
    for deg in np.arange(0.0, 60.0, 0.5):
        rot = _rotation(axis, math.radians(deg))
        q = (points - pivot) @ rot.T + pivot
        com = (com0 - pivot) @ rot.T + pivot
        depth = np.clip(q[:, 2] - gel_z, 0.0, None)
        w = k_n_mm3 * depth * areas  # N per sample
        load = float(w.sum())
        if load <= 0:
            if (com - pivot) @ outward >= 0:  # out of the gel, its weight beyond the pivot: it falls over
                worst["angle_deg"] = float(deg)
                return worst
            continue
        lever = (q - pivot) @ (-outward)  # horizontal, behind the pivot
        resisting = float((w * lever).sum() + weight * ((com - pivot) @ (-outward)))
        if resisting <= 0:  # the gel's load and the weight both act beyond the pivot: it goes over
            worst["angle_deg"] = float(deg)
            return worst
        height = float((w * q[:, 2]).sum() / load)
        drag = resisting / height
        use = max(drag / (MU_MAT * (load + weight)), drag / (MU_GEL * load))
        worst = {"friction_use": max(worst["friction_use"], use), "load_n": max(worst["load_n"], load),
                 "depth_mm": max(worst["depth_mm"], float(depth.max())), "angle_deg": float(deg)}
    return worst


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--press", type=float, default=1.0, help="mm into the gel at the start")
    p.add_argument("--modulus-n-mm3", type=float, default=0.15, help="foundation modulus K = E / h, N/mm^3")
    args = p.parse_args(argv)
    verts, points, areas = die_on_a_face()
    com = verts.mean(axis=0)
    bottom = np.flatnonzero(np.abs(verts[:, 2]) < 1e-9)
    print(f"d20 pressed {args.press:g} mm into a gel of K = {args.modulus_n_mm3:g} N/mm^3, carriage height held:")
    print(f"{'pivot':>8} {'tips at':>8} {'friction use':>12} {'max load N':>10} {'deepest mm':>10}")
    for name, pivot in (("edge", (verts[bottom[0]] + verts[bottom[1]]) / 2), ("vertex", verts[bottom[0]])):
        outward = pivot - com
        outward[2] = 0.0
        outward /= np.linalg.norm(outward)
        r = tip(verts, points, areas, pivot, outward, press_mm=args.press, k_n_mm3=args.modulus_n_mm3)
        print(f"{name:>8} {r['angle_deg']:7.1f}° {r['friction_use']:12.2f} {r['load_n']:10.2f} {r['depth_mm']:10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
