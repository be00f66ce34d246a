"""Does a press read what the gel carries? The load cell during a press against K x the imprint.

For each task the rig is reset and the carriage lowered in 0.2 mm moves (the contact search's
step, `ContactProtocol.contact_step_mm`) with no guard, from its start pose until the imprint is
4 steps deep or the load passes 8 N. Per move it prints the largest load seen during the move
(sampled every 10 um of travel), the load at its end and K times the integral of the imprint the
optics draw then (the elastic foundation's load, gel_bed.py), and the same two after a 0.3 s hold
(the gel relaxes up to 30 % of it). Only the moves in contact are shown. A load far above K x
imprint while the gel closes is the contact's dynamics, not the gel (docs/yielding-gel.md). On
every level the moves in free air read 0.5-0.65 N at their peaks: the pad's mass accelerating on
its mount.

Usage (from the repository root)::

    python benchmarks/press_overshoot.py [--level bench] [--task stick die ball]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from tactile_studio.provenance import describe
from tactile_studio.rig import open_rig, sim_spec
from tactile_studio.rig.sim.bench import LEVELS, GelBench

K = GelBench().foundation_modulus_n_mm3  # N/mm^3
STEP_MM = 0.2


def k_imprint_n(rig) -> float:
    return K * float(rig.sensor.indentation_mm().sum()) * rig.sensor.grid.mm_per_px**2


def press(task: str, level: str, seed: int) -> list[tuple[float, float, float, float, float, float]]:
    """(lowered mm, peak N, end N, K x imprint N, held N, held K x imprint N) per move."""
    rows = []
    with open_rig(sim_spec(task, level), seed=seed) as rig:
        rig.reset(np.random.default_rng(seed))
        stage = rig.stage
        x, y, z = stage.position_mm
        deep = 0
        for i in range(1, 60):
            peak = [0.0]

            def watch(peak: list[float] = peak) -> bool:
                peak[0] = max(peak[0], rig.force_n())
                return False

            stage.move_to_watched(x, y, z - STEP_MM * i, stop_when=watch, every_mm=0.01)
            end, imprint = rig.force_n(), k_imprint_n(rig)
            rig.world.settle(0.3)
            rows.append((STEP_MM * i, peak[0], end, imprint, rig.force_n(), k_imprint_n(rig)))
            deep += imprint > 0.05
            if deep >= 4 or end > 8.0:
                break
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", default="bench", choices=LEVELS)
    ap.add_argument("--task", nargs="+", default=["stick", "die", "ball"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    print(describe())
    for task in args.task:
        print(f"{task} on the {args.level} level: lowered mm | peak N | end N | K x imprint N | after 0.3 s: N, K x imprint N")
        for row in press(task, args.level, args.seed):
            if row[3] > 0.005 or row[2] > 0.05:
                print("  {:4.1f} | {:5.2f} | {:5.2f} | {:5.2f} | {:5.2f}, {:5.2f}".format(*row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
