"""Tune the centroid baseline fairly: a grid over its signed gain on held-out goals.

The baseline has one free parameter, the signed step length per pixel of centroid error
(:class:`~tactile_studio.control.centroid.CentroidConfig`). Its sign says whether the
contact moves with or against the sensor, its size how far. Each gain of the grid runs on
``episodes`` goal/start pairs drawn from seeds that the benchmark never uses
(``default_rng([TUNE_SALT, seed, i, k])``), with the benchmark's protocol otherwise; the
gain with the lowest median L2 (die: the highest success rate, then the lowest median L2)
is the task's constant in ``centroid.TASK_GAINS``. MPC gets no such tuning on the test
goals either: its settings are the paper's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tactile_studio.bench.goals import GoalConfig, make_goal
from tactile_studio.bench.table1 import median_or_none
from tactile_studio.control.centroid import GAIN_GRID, CentroidConfig, CentroidController
from tactile_studio.control.episode import RunConfig, run_episode
from tactile_studio.rig import open_rig

TUNE_SALT = 7919  # keeps the tuning goals disjoint from the benchmark's [seed, i, k] streams


@dataclass(frozen=True)
class GainScore:
    gain_mm_per_px: float
    median_l2_mm: float | None
    success_rate: float | None  # die only


def tune_centroid(task: str, *, episodes: int = 10, seed: int = 0, gains=GAIN_GRID,
                  run_cfg: RunConfig | None = None, goal_cfg: GoalConfig | None = None,
                  progress: Callable[[GainScore], None] | None = None) -> tuple[float, list[GainScore]]:
    """Score every gain of ``gains`` on held-out goals; returns (best gain, all scores)."""
    rc = run_cfg or RunConfig()
    scores = []
    with open_rig(f"sim:{task}", seed=seed) as rig:
        goals = [make_goal(rig, np.random.default_rng([TUNE_SALT, seed, i, 0]), goal_cfg=goal_cfg, run_cfg=rc)
                 for i in range(episodes)]
        for gain in gains:
            l2, success = [], []
            for i, goal in enumerate(goals):
                ctrl = CentroidController(CentroidConfig(gain_mm_per_px=float(gain)))
                rec = run_episode(rig, ctrl, goal.image, config=rc, rng=np.random.default_rng([TUNE_SALT, seed, i, 1]),
                                  goal_truth=goal.truth)
                l2.append(rec.metrics["l2_mm"])
                success.append(rec.metrics["success"])
            rate = float(np.mean([bool(s) for s in success])) if task == "die" else None
            score = GainScore(float(gain), median_or_none(l2), rate)
            scores.append(score)
            if progress is not None:
                progress(score)

    def key(s: GainScore):
        return (-(s.success_rate or 0.0), np.inf if s.median_l2_mm is None else s.median_l2_mm)

    return min(scores, key=key).gain_mm_per_px, scores
