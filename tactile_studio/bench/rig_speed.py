"""How many control steps per second the simulated rig runs.

One step is what data collection and MPC do each time step: a stage move of up to 6 mm
(with the physics that carries it out and lets the scene settle), a 240x320 render and
the 48x64 model image. The sensor is kept in contact, as during collection.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from tactile_studio.rig import open_rig, sim_spec, to_model_image
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL, LEVELS


@dataclass(frozen=True)
class RigSpeed:
    task: str
    level: str
    steps: int
    median_step_s: float
    median_physics_s: float
    median_render_s: float
    median_cpu_s: float  # this process's CPU per step (time.process_time): less disturbed by other work
    cpu_per_wall: float  # ~1.0 means one core was used
    mean_move_mm: float

    @property
    def steps_per_s(self) -> float:
        """Throughput from the median step time."""
        return 1.0 / self.median_step_s


def measure_rig_speed(task: str, *, level: str = DEFAULT_LEVEL, steps: int = 300, seed: int = 0,
                      max_step_mm: float = 6.0) -> RigSpeed:
    """Time ``steps`` random in-contact control steps on ``sim:<task>:<level>``, single-threaded."""
    return measure_rig_speeds(task, levels=(level,), steps=steps, seed=seed, max_step_mm=max_step_mm)[0]


def measure_rig_speeds(task: str, *, levels: tuple[str, ...] = LEVELS, steps: int = 300, seed: int = 0,
                       max_step_mm: float = 6.0) -> list[RigSpeed]:
    """Time ``steps`` random in-contact control steps of ``task`` at each level, single-threaded.

    The levels take turns step by step (the same random targets, relative to each rig's own
    contact height), so a shared machine's load falls on all of them alike: compare their
    medians as ratios.
    """
    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed)
    rigs = [open_rig(sim_spec(task, level), seed=seed) for level in levels]
    try:
        z_contact = []
        for rig in rigs:
            rig.press(0.8)
            z_contact.append(float(rig.stage.position_mm[2]))
        times = [{"step": [], "physics": [], "render": [], "cpu": [], "moved": []} for _ in rigs]
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for _ in range(steps):
            delta = np.array([*rng.uniform(-max_step_mm, max_step_mm, size=2), rng.uniform(-0.5, 0.5)])
            for rig, z0, t in zip(rigs, z_contact, times, strict=True):
                stage = rig.stage
                here = stage.position_mm
                target = stage.limits.clip(here + delta)
                target[2] = np.clip(target[2], z0 - 0.7, z0 + 0.3)
                c0, t0 = time.process_time(), time.perf_counter()
                stage.move_to(*target)
                t1 = time.perf_counter()
                to_model_image(rig.sensor.read())
                t2 = time.perf_counter()
                t["cpu"].append(time.process_time() - c0)
                t["step"].append(t2 - t0)
                t["physics"].append(t1 - t0)
                t["render"].append(t2 - t1)
                t["moved"].append(float(np.linalg.norm(target - here)))
        cpu_per_wall = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    finally:
        for rig in rigs:
            rig.close()
    return [RigSpeed(task=task, level=level, steps=steps, median_step_s=float(np.median(t["step"])),
                     median_physics_s=float(np.median(t["physics"])), median_render_s=float(np.median(t["render"])),
                     median_cpu_s=float(np.median(t["cpu"])), cpu_per_wall=cpu_per_wall, mean_move_mm=float(np.mean(t["moved"])))
            for level, t in zip(levels, times, strict=True)]
