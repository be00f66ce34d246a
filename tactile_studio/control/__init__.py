"""Acting toward a goal tactile image: the CEM planner, the controllers, and recorded runs.

The controllers share one small interface, defined here so that every module of the
package (and the studio) can import it without importing a controller:

- :class:`Observation` is what a controller sees each step: the sensor's frame and the
  action the runner really executed since the previous observation (after clipping).
- :class:`ControlStep` is what it answers: the action to send (mm) plus, for MPC, the
  plan, the predicted frames of that plan, its cost and the time replanning took.
- :class:`Controller` is the protocol: ``reset(goal, background)`` then ``act(obs)``.

Modules: :mod:`~tactile_studio.control.cem` (the optimizer),
:mod:`~tactile_studio.control.mpc` (tactile MPC), :mod:`~tactile_studio.control.centroid`
(the paper's baseline), :mod:`~tactile_studio.control.episode` (run and record).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

# "mpc_plus": the paper's planner with three additions that are not in the paper, as the
# bench's ``mpc_plus`` row and the studio's Run MPC defaults use them (``MPCConfig`` fields;
# the refinement measured on the benchmark's first 10 ball goals, the other two on 10 held-out
# goals per task; docs/control.md). Here, not in ``mpc``, so that the studio can
# show them without importing torch.
REFINE_STEPS = 20  # Adam steps polishing CEM's best plans (ball: 0.23 mm with CEM alone -> 0.09)
ACTION_PENALTY = 1e-3  # control-effort penalty (ball, 10 held-out goals: 0.104 mm at 0 -> 0.058)
OFFSET_CORRECTION = True  # output-disturbance correction (ball 0.058 -> 0.051, stick 0.45 -> 0.26)
OFF_CONTACT = "image"  # how predicted frames off the object are scored (MPCConfig.off_contact): as the paper
MPC_PLUS = {"refine_steps": REFINE_STEPS, "action_penalty": ACTION_PENALTY, "offset_correction": OFFSET_CORRECTION,
            "off_contact": OFF_CONTACT}
MPC_PAPER = {"refine_steps": 0, "action_penalty": 0.0, "offset_correction": False, "off_contact": "image"}  # none of them


@dataclass(frozen=True)
class Observation:
    """What a controller sees at one step.

    Attributes:
        frame: RGB ``uint8 (H, W, 3)``, the sensor's frame now (native or model size).
        executed_mm: (3,) the displacement actually executed since the previous
            observation (after the runner's clipping), or None at the first step.
        position_mm: (3,) stage position, where known (controllers here do not use it).
        step: the index of this control step, from 0.
    """

    frame: np.ndarray
    executed_mm: np.ndarray | None = None
    position_mm: np.ndarray | None = None
    step: int = 0


@dataclass
class ControlStep:
    """A controller's answer.

    Attributes:
        action_mm: (3,) displacement to execute now, mm (the runner may clip it further).
        plan_mm: (H, 3) the best planned sequence at step resolution (MPC), else None.
        predicted: (H, h, w, 3) uint8 frames the model predicts for ``plan_mm`` (MPC), else None.
        cost: the plan's cost (MPC), or the centroid distance in px (baseline), or None.
        replan_s: wall time spent deciding, s.
        info: anything else worth recording (per-iteration CEM costs, centroids...).
    """

    action_mm: np.ndarray
    plan_mm: np.ndarray | None = None
    predicted: np.ndarray | None = None
    cost: float | None = None
    replan_s: float = 0.0
    info: dict = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """Something that drives the sensor toward a goal image."""

    name: str

    def reset(self, goal: np.ndarray, background: np.ndarray) -> None:
        """Start a new run toward ``goal`` (RGB uint8, any size); ``background`` is a no-contact frame."""
        ...

    def act(self, obs: Observation) -> ControlStep:
        """Decide the next action from the newest observation."""
        ...


__all__ = ["ControlStep", "Controller", "Observation"]
