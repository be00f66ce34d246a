"""Replan time of the predictors and of the planners at the paper's CEM budget, side by side in one run.

A replan is what tactile MPC does every control step: encode the context, then CEM with
3 iterations x 100 samples over a 15-step horizon (5 actions x 3 repeats), each sample's
frames predicted and scored by pixel MSE to the goal. Both models run in the same process,
alternately, so the ratio is fair on a noisy machine. :func:`compare_planners` times the
``mpc`` and ``mpc_plus`` controllers with a task's bundled model the same way.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from tactile_studio.control import Observation
from tactile_studio.control.mpc import MPCConfig, TactileMPC
from tactile_studio.control.registry import load_model, mpc_config
from tactile_studio.model.checkpoint import bundled_name, count_parameters
from tactile_studio.model.predictor import TactilePredictor, config_for
from tactile_studio.rig import open_rig


@dataclass(frozen=True)
class ReplanTiming:
    config: str
    parameters: int
    replans: int
    median_s: float
    p90_s: float


def _frames(task: str, seed: int) -> list[np.ndarray]:
    """A few real in-contact sensor frames of the simulated task (context and goal)."""
    with open_rig(f"sim:{task}", seed=seed) as rig:
        rig.press(0.8)
        frames = [rig.sensor.read()]
        for move in [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (-2.0, -1.0, 0.0)]:
            rig.stage.move_by(*move)
            frames.append(rig.sensor.read())
    return frames


def time_replans(model: TactilePredictor, frames: list[np.ndarray], *, replans: int, samples: int = 100,
                 iterations: int = 3, horizon: int = 15, seed: int = 0) -> list[float]:
    """Wall seconds of each of ``replans`` MPC steps with ``model``."""
    cfg = MPCConfig(horizon=horizon, zero_first_action=False).overridden(
        cem={"iterations": iterations, "samples": samples})
    mpc = TactileMPC(model, cfg, rng=np.random.default_rng(seed))
    mpc.reset(frames[-1])
    out = []
    for i in range(replans):
        step = mpc.act(Observation(frame=frames[i % (len(frames) - 1)], executed_mm=np.zeros(3), step=i))
        out.append(step.replan_s)
    return out


def compare_replan_times(configs: dict[str, int], *, task: str = "ball", samples: int = 100,
                         iterations: int = 3, horizon: int = 15, seed: int = 0) -> list[ReplanTiming]:
    """Time ``configs`` ({config name: replans}) alternately, one replan of each in turn.

    Untrained weights: the time of a forward pass does not depend on their values.
    """
    torch.manual_seed(seed)
    frames = _frames(task, seed)
    models = {name: TactilePredictor(config_for(name, context=2), task=task).eval() for name in configs}
    times: dict[str, list[float]] = {name: [] for name in configs}
    for name in configs:  # warm-up: first calls allocate
        time_replans(models[name], frames, replans=1, samples=samples, iterations=1, horizon=horizon)
    for round_ in range(max(configs.values())):
        for name, wanted in configs.items():
            if round_ < wanted:
                times[name] += time_replans(models[name], frames, replans=1, samples=samples,
                                            iterations=iterations, horizon=horizon, seed=seed + round_)
    return [ReplanTiming(name, count_parameters(models[name]), len(t), float(np.median(t)),
                         float(np.percentile(t, 90))) for name, t in times.items()]


@dataclass(frozen=True)
class PlannerTiming:
    task: str
    controller: str
    replans: int
    median_s: float
    p90_s: float


def compare_planners(task: str, *, replans: int, level: str = "bench", seed: int = 0) -> list[PlannerTiming]:
    """Replan seconds of ``mpc`` and ``mpc_plus`` with ``task``'s bundled model for ``level``, at
    their configs as the benchmark runs them (the paper's CEM; MPC+ adds its refinement and offset
    correction), one replan of each in turn from the same real frames."""
    model = load_model(bundled_name(task, level), task)
    frames = _frames(task, seed)
    names = ("mpc", "mpc_plus")
    planners = {n: TactileMPC(model, replace(mpc_config(n), zero_first_action=False),
                              rng=np.random.default_rng(seed), task=task) for n in names}
    times: dict[str, list[float]] = {n: [] for n in names}
    for mpc in planners.values():
        mpc.reset(frames[-1])
        mpc.act(Observation(frame=frames[0], executed_mm=np.zeros(3), step=0))  # warm-up: first calls allocate
    for i in range(replans):
        for n, mpc in planners.items():
            step = mpc.act(Observation(frame=frames[i % (len(frames) - 1)], executed_mm=np.zeros(3), step=i + 1))
            times[n].append(step.replan_s)
    return [PlannerTiming(task, n, len(t), float(np.median(t)), float(np.percentile(t, 90))) for n, t in times.items()]


def wall_clock(fn, *args, **kwargs):
    t0 = time.perf_counter()
    result = fn(*args, **kwargs)
    return result, time.perf_counter() - t0
