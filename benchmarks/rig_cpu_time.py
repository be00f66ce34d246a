"""CPU time per control step of two simulator levels side by side: a speed ratio that a shared,
loaded machine disturbs less than wall time.

    python benchmarks/rig_cpu_time.py [--steps 80] [--tasks ball,stick,die] [--levels bench,yielding]

The steps are ``tactile-studio bench-rig``'s (a random in-contact move of up to 6 mm, the physics,
the 240x320 render and the 48x64 image), the same random targets on each level in turn, timed
with ``time.process_time`` (this process's CPU, one thread). Prints per task the median CPU ms
per step of each level and the second level's speed as a share of the first's. Run two commits
interleaved (a worktree each, ``PYTHONPATH`` pointing at it) to compare them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tactile_studio.provenance import describe  # noqa: E402
from tactile_studio.rig import open_rig, sim_spec, to_model_image  # noqa: E402


def cpu_ms_per_step(task: str, levels: list[str], steps: int, seed: int = 0) -> list[float]:
    """Median CPU ms per control step of ``task`` on each of ``levels``."""
    rng = np.random.default_rng(seed)
    rigs = [open_rig(sim_spec(task, level), seed=seed) for level in levels]
    try:
        z_contact = []
        for rig in rigs:
            rig.press(0.8)
            z_contact.append(float(rig.stage.position_mm[2]))
        cpu: list[list[float]] = [[] for _ in rigs]
        for _ in range(steps):
            delta = np.array([*rng.uniform(-6.0, 6.0, size=2), rng.uniform(-0.5, 0.5)])
            for rig, z0, times in zip(rigs, z_contact, cpu, strict=True):
                stage = rig.stage
                target = stage.limits.clip(stage.position_mm + delta)
                target[2] = np.clip(target[2], z0 - 0.7, z0 + 0.3)
                t0 = time.process_time()
                stage.move_to(*target)
                to_model_image(rig.sensor.read())
                times.append(time.process_time() - t0)
    finally:
        for rig in rigs:
            rig.close()
    return [float(np.median(t)) * 1e3 for t in cpu]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--tasks", default="ball,stick,die")
    ap.add_argument("--levels", default="bench,yielding", help="two levels, the first the reference")
    args = ap.parse_args()
    levels = args.levels.split(",")
    if len(levels) != 2:
        ap.error(f"--levels takes two levels, comma-separated, got {args.levels!r}")
    cv2.setNumThreads(1)
    print(f"measured with {describe()}")
    for task in args.tasks.split(","):
        ref, other = cpu_ms_per_step(task, levels, args.steps)
        print(f"{task:6} {levels[0]} {ref:6.2f} ms  {levels[1]} {other:6.2f} ms  "
              f"{levels[1]} speed / {levels[0]} speed {ref / other:.2f}", flush=True)


if __name__ == "__main__":
    main()
