"""Does a drag tip the die? The statics check of issue 24, on today's simulated gel.

For each of 8 directions (every 45 degrees) the bench die is reset, pressed ``--press`` mm past
first contact through the contact guard (as a run presses), then dragged ``--drag`` mm
sideways holding depth, either in 1 mm moves or in one move. It prints per direction whether
the die turned a face, how far it slid on the mat, how far its centre rose, and the largest
force seen, then the counts. Everything goes through the public rig API and
``ground_truth()``; nothing here changes the rig.

Issue 24's target for a gel that yields: pressed 1 mm and dragged 6 mm, the die tips in at
least 6 of 8 directions with the force never above 6 N. (A rigid plate pressed flat on the
top face holds the die level; under a real 2 mm silicone gel its edges sink in and it tips
once the drag exceeds roughly 0.2-0.4 of the press force.)

Usage (from the repository root)::

    python benchmarks/die_drag_tips.py [--level bench] [--press 1.0] [--drag 6.0] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from tactile_studio.control.episode import RunConfig
from tactile_studio.provenance import describe
from tactile_studio.rig import open_rig, sim_spec
from tactile_studio.rig.contact import guarded_stage, in_contact, press_to_contact
from tactile_studio.rig.sim.bench import LEVELS


def drag(rig, direction_deg: float, *, press_mm: float, drag_mm: float, step_mm: float, seed: int) -> dict:
    """One reset, press and drag; the die's outcome."""
    cfg = RunConfig()
    rig.reset(np.random.default_rng([seed, int(direction_deg)]))
    stage = guarded_stage(rig, cfg)
    background = rig.sensor.background()
    start = rig.ground_truth()
    z_contact = press_to_contact(stage, lambda: in_contact(rig, background, cfg), cfg)
    here = np.asarray(stage.position_mm, dtype=float)
    held = stage.move_to_holding_depth(here[0], here[1], z_contact - press_mm)  # where the guard let it go
    pressed = rig.ground_truth()
    unit = np.array([math.cos(math.radians(direction_deg)), math.sin(math.radians(direction_deg)), 0.0])
    peak_force, peak_rise, moved = rig.force_n(), 0.0, 0.0
    while moved < drag_mm - 1e-9:
        step = min(step_mm, drag_mm - moved)
        # from where the stage was sent, not its read-back (which the load lifts by microns a move)
        target = stage.limits.clip(np.asarray(held, dtype=float) + step * unit)
        held = stage.move_to_holding_depth(*target)
        moved += step
        truth = rig.ground_truth()
        peak_force = max(peak_force, rig.force_n())
        peak_rise = max(peak_rise, float(truth.object_pos_mm[2] - pressed.object_pos_mm[2]))
    end = rig.ground_truth()
    return {"direction_deg": direction_deg, "tipped": end.die_top_face != start.die_top_face,
            "faces": (start.die_top_face, end.die_top_face),
            "slide_mm": float(np.linalg.norm(end.object_pos_mm[:2] - pressed.object_pos_mm[:2])),
            "rise_mm": peak_rise, "peak_force_n": peak_force, "press_force_n": pressed.force_n}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--level", default="bench", choices=LEVELS)
    p.add_argument("--press", type=float, default=1.0, help="mm past first contact")
    p.add_argument("--drag", type=float, default=6.0, help="mm sideways")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    print(f"measured with {describe()}")
    with open_rig(sim_spec("die", args.level), seed=args.seed) as rig:
        for label, step in (("1 mm moves", 1.0), ("one move", args.drag)):
            rows = [drag(rig, d, press_mm=args.press, drag_mm=args.drag, step_mm=step, seed=args.seed)
                    for d in range(0, 360, 45)]
            print(f"\n{args.level} die, pressed {args.press:g} mm, dragged {args.drag:g} mm in {label}:")
            print(f"{'dir deg':>7} {'tipped':>6} {'faces':>9} {'slide mm':>8} {'rise mm':>7} {'press N':>7} {'peak N':>6}")
            for r in rows:
                print(f"{r['direction_deg']:7.0f} {str(r['tipped']):>6} {r['faces'][0]:>4}->{r['faces'][1]:<3} "
                      f"{r['slide_mm']:8.2f} {r['rise_mm']:7.2f} {r['press_force_n']:7.2f} {r['peak_force_n']:6.2f}")
            tips = sum(r["tipped"] for r in rows)
            print(f"tipped in {tips} of 8; median slide {np.median([r['slide_mm'] for r in rows]):.2f} mm; "
                  f"peak force {max(r['peak_force_n'] for r in rows):.2f} N")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
