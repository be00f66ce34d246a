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

from tactile_studio.rig import open_rig, to_model_image


@dataclass(frozen=True)
class RigSpeed:
    task: str
    steps: int
    median_step_s: float
    median_physics_s: float
    median_render_s: float
    cpu_per_wall: float  # ~1.0 means one core was used
    mean_move_mm: float

    @property
    def steps_per_s(self) -> float:
        """Throughput from the median step time."""
        return 1.0 / self.median_step_s


def measure_rig_speed(task: str, *, steps: int = 300, seed: int = 0, max_step_mm: float = 6.0) -> RigSpeed:
    """Time ``steps`` random in-contact control steps on ``sim:<task>``, single-threaded."""
    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed)
    with open_rig(f"sim:{task}", seed=seed) as rig:
        rig.press(0.8)
        stage = rig.stage
        z_contact = float(stage.position_mm[2])
        limits = stage.limits
        step_s, physics_s, render_s, moved = [], [], [], []
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for _ in range(steps):
            here = stage.position_mm
            delta = np.array([*rng.uniform(-max_step_mm, max_step_mm, size=2), rng.uniform(-0.5, 0.5)])
            target = limits.clip(here + delta)
            target[2] = np.clip(target[2], z_contact - 0.7, z_contact + 0.3)
            t0 = time.perf_counter()
            stage.move_to(*target)
            t1 = time.perf_counter()
            frame = rig.sensor.read()
            to_model_image(frame)
            t2 = time.perf_counter()
            step_s.append(t2 - t0)
            physics_s.append(t1 - t0)
            render_s.append(t2 - t1)
            moved.append(float(np.linalg.norm(target - here)))
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    return RigSpeed(task=task, steps=steps, median_step_s=float(np.median(step_s)),
                    median_physics_s=float(np.median(physics_s)), median_render_s=float(np.median(render_s)),
                    cpu_per_wall=cpu / wall, mean_move_mm=float(np.mean(moved)))
