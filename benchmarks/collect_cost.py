"""What a collection episode costs on each level: CPU seconds per episode of the datasets' random
exploration (``collect_episode``, the contact guard on every move), the bench level (its gel
yields) against the plate level (a rigid plate).

    python benchmarks/collect_cost.py [--task all] [--episodes 6]

For each task a rig per level is opened and the same episodes (seed 0, indices 0..N-1) are
collected on each, the levels taking turns episode by episode, so that a shared machine's load
falls on both alike. It prints the median process CPU time per episode and their ratio. Unlike
``tactile-studio bench-rig`` (unguarded moves, a render per step), this is what ``tactile-studio
collect`` does per episode: guarded moves, whose sub-steps call the physics' bookkeeping every
step or two, presses to contact, lifts and the images. OpenCV runs single-threaded here, as in
``bench-rig``: its thread pool's idle spinning would count as this process's CPU.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import cv2
import numpy as np

from tactile_studio.data.collect import CollectConfig, collect_episode, episode_rng
from tactile_studio.provenance import describe
from tactile_studio.rig import open_rig, sim_spec

TASKS = ("ball", "stick", "die")
LEVELS = ("plate", "bench")


def measure(task: str, episodes: int) -> dict[str, float]:
    """Median CPU seconds per episode of ``task`` on each of :data:`LEVELS`."""
    cv2.setNumThreads(1)
    rigs = {level: open_rig(sim_spec(task, level), seed=0) for level in LEVELS}
    cpu: dict[str, list[float]] = {level: [] for level in LEVELS}
    try:
        for i in range(episodes):
            for level, rig in rigs.items():
                c0 = time.process_time()
                collect_episode(rig, CollectConfig(episodes=1), episode_rng(0, i))
                cpu[level].append(time.process_time() - c0)
    finally:
        for rig in rigs.values():
            rig.close()
    return {level: float(np.median(times)) for level, times in cpu.items()}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", choices=(*TASKS, "all"), default="all")
    p.add_argument("--episodes", type=int, default=6)
    args = p.parse_args(argv)
    print(f"measured with {describe()}; load average {os.getloadavg()[0]:.1f} at the start")
    print(f"{'task':6} {'plate s/ep':>10} {'bench s/ep':>10} {'bench/plate':>11}")
    for task in TASKS if args.task == "all" else (args.task,):
        s = measure(task, args.episodes)
        print(f"{task:6} {s['plate']:10.2f} {s['bench']:10.2f} {s['bench'] / s['plate']:11.2f}", flush=True)
    print(f"median CPU per episode over {args.episodes} episodes; load average {os.getloadavg()[0]:.1f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
