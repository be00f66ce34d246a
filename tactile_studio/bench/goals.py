"""Benchmark goals, made as a user would make them.

From a reset, the sensor presses into the object as at the start of a run, then makes a
few random in-contact moves (the data's action distribution, shorter steps) to reach a
random reachable configuration; the frame there is the goal image, and the simulator's
ground truth there scores the runs. On the bench level half the stick's goals also lift
off, move and press again before more moves (the paper's Fig. 3), so reaching them takes
a lift. A goal is re-drawn (from the same generator) when its
contact is too close to the edge of the gel to be seen whole, or, for the die, when the
moves left the start face on top (a goal the die already satisfies tests nothing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tactile_studio.control.episode import RigSession, RunConfig
from tactile_studio.control.records import truth_dict
from tactile_studio.errors import RecordingError
from tactile_studio.rig.base import Rig
from tactile_studio.tasks import task_spec


@dataclass(frozen=True)
class GoalConfig:
    """How goals are drawn."""

    moves: tuple[int, int] = (2, 4)  # random in-contact moves, inclusive range
    move_xy_mm: float = 4.0  # +- per move in x and y (the data allow 6; shorter keeps the contact in view)
    move_z_mm: float = 0.5  # +- per move in z: a goal's moves stay pressed (its lifts are the repositions below)
    edge_margin_mm: float = 3.0  # the goal's contact centroid stays this far inside the field of view
    field_half_mm: tuple[float, float] = (16.0, 12.0)  # half the gel's field of view (x, y), sim sensor
    attempts: int = 200  # the bench die turns a face in about one short goal of ten (ideal: most)
    # Lift-reposition-press cycles inside a goal (press, deflect, lift, reposition, press,
    # deflect: the paper's Fig. 3), drawn from this inclusive range. None: the rig's default,
    # (0, 1) for the stick on the bench level (half its goals need a lift), else (0, 0).
    repositions: tuple[int, int] | None = None
    reposition_xy_mm: float = 4.0  # +- in x and y, while lifted


@dataclass
class Goal:
    """A goal image and what the simulator knew there."""

    image: np.ndarray  # RGB uint8 (H, W, 3), native size
    truth: dict  # truth_dict(): centroid_mm, die_top_face, stick_deflection_deg, force_n
    start_truth: dict  # the truth right after pressing, before the moves
    attempts: int
    repositions: int = 0  # lift-reposition-press cycles it took: > 0, reaching it from the start takes a lift


def make_goal(rig: Rig, rng: np.random.Generator, *, goal_cfg: GoalConfig | None = None,
              run_cfg: RunConfig | None = None) -> Goal:
    """Draw a goal on a simulated rig (see the module docstring); the sensor is lifted afterwards."""
    gc, rc = goal_cfg or GoalConfig(), run_cfg or RunConfig()
    if not rig.is_simulated:
        raise RecordingError("benchmark goals need the simulator's ground truth; use a sim:* rig")
    for attempt in range(1, gc.attempts + 1):
        session = RigSession(rig, rc)
        session.start(rng)
        start_truth = truth_dict(rig.ground_truth())
        lo, hi = gc.repositions if gc.repositions is not None else default_repositions(rig)
        cycles = 1 + (int(rng.integers(lo, hi + 1)) if hi > lo else lo)  # no draw where there is no choice
        for cycle in range(cycles):
            if cycle:
                session.reposition(rng.uniform(-gc.reposition_xy_mm, gc.reposition_xy_mm, size=2), rng)
            for _ in range(int(rng.integers(gc.moves[0], gc.moves[1] + 1))):
                xy = rng.uniform(-gc.move_xy_mm, gc.move_xy_mm, size=2)
                session.move(np.array([*xy, rng.uniform(-gc.move_z_mm, gc.move_z_mm)]))
        image, truth = rig.sensor.read(), truth_dict(rig.ground_truth())
        session.lift()
        if _acceptable(truth, start_truth, gc):
            return Goal(image=image, truth=truth, start_truth=start_truth, attempts=attempt,
                        repositions=cycles - 1)
    raise RecordingError(f"no acceptable goal on {rig.spec} in {gc.attempts} attempts (contact lost or at the edge)")


def default_repositions(rig: Rig) -> tuple[int, int]:
    """How many lift-reposition-press cycles a goal on ``rig`` may take (see GoalConfig): the task's."""
    return task_spec(rig.task).repositions(getattr(rig, "level", None))


def _acceptable(truth: dict, start_truth: dict, gc: GoalConfig) -> bool:
    c = truth["centroid_mm"]
    if c is None:
        return False
    if abs(c[0]) > gc.field_half_mm[0] - gc.edge_margin_mm or abs(c[1]) > gc.field_half_mm[1] - gc.edge_margin_mm:
        return False
    if truth["die_top_face"] is not None and truth["die_top_face"] == start_truth["die_top_face"]:
        return False
    return True
