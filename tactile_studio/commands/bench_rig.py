"""``tactile-studio bench-rig``: control steps per second of the simulated rig."""

from __future__ import annotations

import argparse
import os

from tactile_studio.rig.sim.bench import LEVELS
from tactile_studio.tasks import TASK_NAMES as SIM_TASKS  # the leaf: no simulator loaded to parse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench-rig",
        help="measure the simulated rig's control steps per second",
        description="Time random in-contact control steps (a move of up to 6 mm, physics, a "
        "240x320 render and the 48x64 image) on one core and print the medians.",
    )
    p.add_argument("--task", choices=[*SIM_TASKS, "all"], default="all")
    p.add_argument("--level", choices=[*LEVELS, "all", "both"], default="all",
                   help="the simulator level (default: all, side by side in one run; both: the old name of all)")
    p.add_argument("--steps", type=int, default=300, help="steps per task (default 300)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tactile_studio.bench.rig_speed import measure_rig_speeds
    from tactile_studio.provenance import describe

    print(f"measured with {describe()}; load average {os.getloadavg()[0]:.1f}")

    tasks = SIM_TASKS if args.task == "all" else (args.task,)
    levels = LEVELS if args.level in ("all", "both") else (args.level,)
    print(f"{'task':6} {'level':8} {'steps/s':>8} {'step ms':>8} {'physics ms':>11} {'render ms':>10} {'cpu ms':>7} {'mean move mm':>13} {'cpu/wall':>9}")
    for task in tasks:
        for r in measure_rig_speeds(task, levels=levels, steps=args.steps, seed=args.seed):
            print(f"{r.task:6} {r.level:8} {r.steps_per_s:8.0f} {r.median_step_s * 1e3:8.2f} "
                  f"{r.median_physics_s * 1e3:11.2f} {r.median_render_s * 1e3:10.2f} {r.median_cpu_s * 1e3:7.2f} "
                  f"{r.mean_move_mm:13.2f} "
                  f"{r.cpu_per_wall:9.2f}")
    print("medians over the steps; one step = move + physics + 240x320 render + 48x64 image; "
          "the levels take turns step by step; cpu ms: this process's CPU per step, which other work "
          "on a shared machine disturbs less than the wall time: compare levels by its ratio")
    return 0
