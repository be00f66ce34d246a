"""Tune the centroid baseline fairly: a grid over its free parameter on held-out goals.

The baseline (:class:`~tactile_studio.control.centroid.CentroidConfig`) has one free
parameter per mode, and a sign that says whether the contact moves with or against the
sensor in the image:

- ``mode="fixed"`` (the paper's): the step length, ``STEP_GRID`` (0.25 ... 6 mm), each
  tried with both signs: the grid picks the sign too;
- ``mode="proportional"`` (a stronger variant, not in the paper): the signed gain,
  ``GAIN_GRID`` (mm per model pixel of error).

Every candidate runs on the same ``episodes`` goal/start pairs, drawn from seeds that the
benchmark never uses (``default_rng([TUNE_SALT, seed, i, k])``), with the benchmark's
protocol otherwise; the candidate with the lowest median L2 (die: the highest success rate,
then the lowest median L2) is the task's constant in its
:class:`~tactile_studio.tasks.CentroidTuning` (``tactile_studio/tasks.py``). MPC gets no such tuning on the test goals either.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from tactile_studio.bench.goals import GoalConfig, make_goal
from tactile_studio.bench.table1 import median_or_none
from tactile_studio.control.centroid import GAIN_GRID, MODES, STEP_GRID, CentroidConfig, CentroidController
from tactile_studio.control.episode import RunConfig, run_episode
from tactile_studio.errors import ConfigError
from tactile_studio.rig import open_rig, sim_spec
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL
from tactile_studio.tasks import task_spec

TUNE_SALT = 7919  # keeps the tuning goals disjoint from the benchmark's [seed, i, k] streams


@dataclass(frozen=True)
class CentroidScore:
    """One candidate's score on the held-out goals.

    ``value`` is the signed step length in mm (fixed: ``sign * step_mm``) or the gain in
    mm/px (proportional).
    """

    mode: str
    value: float
    median_l2_mm: float | None
    median_mse: float | None
    success_rate: float | None  # die only

    def config(self, **overrides) -> CentroidConfig:
        """The controller config this score is for."""
        if self.mode == "fixed":
            return CentroidConfig(mode="fixed", sign=1 if self.value > 0 else -1, step_mm=abs(self.value), **overrides)
        return CentroidConfig(mode="proportional", gain_mm_per_px=self.value, **overrides)


def default_grid(mode: str) -> tuple[float, ...]:
    """The candidates of ``mode``: signed step lengths (both signs of STEP_GRID) or GAIN_GRID."""
    if mode == "fixed":
        return tuple(-s for s in reversed(STEP_GRID)) + tuple(STEP_GRID)
    if mode == "proportional":
        return tuple(GAIN_GRID)
    raise ConfigError(f"the centroid mode must be one of {', '.join(MODES)}, got {mode!r}")


def tune_centroid(task: str, *, mode: str = "fixed", level: str = DEFAULT_LEVEL, episodes: int = 10, seed: int = 0,
                  grid: Sequence[float] | None = None, run_cfg: RunConfig | None = None,
                  goal_cfg: GoalConfig | None = None,
                  progress: Callable[[CentroidScore], None] | None = None) -> tuple[CentroidScore, list[CentroidScore]]:
    """Score every candidate of ``grid`` (default :func:`default_grid`) on held-out goals.

    Returns:
        (the best score, all scores in grid order).
    """
    values = default_grid(mode) if grid is None else tuple(float(v) for v in grid)
    if not values or any(v == 0 for v in values):
        raise ConfigError(f"the tuning grid must be non-empty and without zeros, got {values!r}")
    rc = run_cfg or RunConfig()
    scores = []
    with open_rig(sim_spec(task, level), seed=seed) as rig:
        goals = [make_goal(rig, np.random.default_rng([TUNE_SALT, seed, i, 0]), goal_cfg=goal_cfg, run_cfg=rc)
                 for i in range(episodes)]
        for value in values:
            probe = CentroidScore(mode, float(value), None, None, None)
            l2, mse, success = [], [], []
            for i, goal in enumerate(goals):
                ctrl = CentroidController(probe.config())
                rec = run_episode(rig, ctrl, goal.image, config=rc, rng=np.random.default_rng([TUNE_SALT, seed, i, 1]),
                                  goal_truth=goal.truth)
                l2.append(rec.metrics["l2_mm"])
                mse.append(rec.metrics["mse"])
                success.append(rec.metrics["success"])
            rate = float(np.mean([bool(s) for s in success])) if task_spec(task).metric == "face" else None
            score = CentroidScore(mode, float(value), median_or_none(l2), median_or_none(mse), rate)
            scores.append(score)
            if progress is not None:
                progress(score)

    def key(s: CentroidScore):
        return (-(s.success_rate or 0.0), np.inf if s.median_l2_mm is None else s.median_l2_mm)

    return min(scores, key=key), scores
