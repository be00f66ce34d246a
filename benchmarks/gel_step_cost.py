"""Where a physics step's time goes, the bench level (its gel yields) against the plate level:
MuJoCo's step, its collision stage alone, and the yielding gel's bed update (per physics step: it
runs every 10).

    python benchmarks/gel_step_cost.py [--task all] [--repeats 5] [--n 400]

For each task and level the rig is reset and pressed 0.8 mm past first contact (``Rig.press``),
then, with the stage held still, ``mj_step``, ``mj_collision`` and the world's every-10-steps
bookkeeping (``SimWorld._after_steps(10)``: on the bench level the bed's update, the field
sampled, the dashpots, the tiles placed and their stiffness) are each timed ``--n`` times in a
row, ``--repeats`` times; the medians are printed in microseconds, with the contact count, the
constraint rows and the solver's iterations in that state. Timing a held state leaves out what a move adds (the
carriage's servo and the objects in motion), so compare the levels as ratios, and take
``tactile-studio bench-rig`` for the control step's throughput.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mujoco  # noqa: E402

from tactile_studio.rig import open_rig, sim_spec  # noqa: E402

TASKS = ("ball", "stick", "die")
LEVELS = ("plate", "bench")
PRESS_MM = 0.8


def median_us(call, n: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            call()
        times.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(times)


def measure(task: str, level: str, n: int, repeats: int) -> dict:
    with open_rig(sim_spec(task, level), seed=0) as rig:
        rig.press(PRESS_MM)
        world = rig.world
        model, data = world.model, world.data
        with world.lock:
            state = {"ncon": data.ncon, "nefc": data.nefc, "iterations": int(data.solver_niter[0]),
                     "pairs": model.npair}
            state["step_us"] = median_us(lambda: mujoco.mj_step(model, data), n, repeats)
            state["collision_us"] = median_us(lambda: mujoco.mj_collision(model, data), n, repeats)
            state["bed_us"] = median_us(lambda: world._after_steps(10), max(1, n // 10), repeats) / 10
    return state


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=(*TASKS, "all"), default="all")
    parser.add_argument("--n", type=int, default=400, help="calls per timing")
    parser.add_argument("--repeats", type=int, default=5, help="timings per figure (their median is printed)")
    args = parser.parse_args(argv)
    tasks = TASKS if args.task == "all" else (args.task,)
    print(f"held {PRESS_MM} mm past first contact; medians of {args.repeats} x {args.n} calls, microseconds per "
          f"physics step; load average {os.getloadavg()[0]:.1f} at the start")
    print(f"{'task':6} {'level':9} {'mj_step':>8} {'collision':>9} {'bed':>6} {'total':>6} "
          f"{'contacts':>8} {'rows':>5} {'iters':>5} {'pairs':>5}")
    for task in tasks:
        for level in LEVELS:
            s = measure(task, level, args.n, args.repeats)
            print(f"{task:6} {level:9} {s['step_us']:8.0f} {s['collision_us']:9.0f} {s['bed_us']:6.0f} "
                  f"{s['step_us'] + s['bed_us']:6.0f} {s['ncon']:8d} {s['nefc']:5d} {s['iterations']:5d} {s['pairs']:5d}")
    print(f"load average {os.getloadavg()[0]:.1f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
