"""The oracle: tactile MPC with the simulator itself as the predictive model (issue 16).

The same planner and cost as :class:`~tactile_studio.control.mpc.TactileMPC` (CEM over
held actions, the pixel MSE of every predicted frame to the goal, the last one x10), with
:class:`SimulatorModel` standing in for the learned predictor: each candidate plan is played
out on a *twin* of the simulated rig (same task, level and effects) started from a snapshot
of the real one (:meth:`SimRig.sim_state`), and the frames it feels are the prediction. The
real rig is only read, never moved, so a run with the oracle is a run like any other.

What it bounds: with a perfect model, how close does this planner, horizon and cost get?
The gap between it and ``mpc`` is the model's; the gap between it and the goal is the
planner's, the horizon's or the cost's. It is approximate in two ways, both on the
conservative side: a twin's frames carry its own sensor noise, and a planned move is sent
straight to the twin's stage (clipped to the travel box), without the run's depth band and
contact guard. A rollout costs real physics and rendering (~0.1 s per plan of 15 steps),
so the oracle plans with a smaller CEM budget than the models (:data:`ORACLE_BUDGET`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from tactile_studio.errors import ConfigError
from tactile_studio.rig.base import MODEL_SIZE
from tactile_studio.rig.contact import ContactProtocol
from tactile_studio.rig.images import to_model_image

ORACLE_BUDGET = {"samples": 24, "iterations": 2}  # CEM: 48 rollouts a replan (the models: 3 x 100)


class SimulatorModel:
    """The simulated rig as a predictor (the interface :class:`TactileMPC` plans through).

    Args:
        rig: the simulated rig the run drives (read only: its state is snapshotted per replan).
        bounds_mm: (3,) the action bounds; None: the task's, as its data are collected
            (+-6 mm in x and y; in z the task's: 6 for the stick and the die, 0.5 for the ball).
        seed: the twin's seed (its sensor noise).
    """

    context_frames = 1  # the simulator's state is the context: the frames are not needed
    predicts_from_frames = False  # so MPC cannot plan ahead from a predicted frame with it

    def __init__(self, rig, *, bounds_mm=None, seed: int = 0):
        if not getattr(rig, "is_simulated", False) or not hasattr(rig, "sim_state"):
            raise ConfigError(f"the oracle plans with the simulator itself, so it needs a simulated rig "
                              f"(sim:TASK), not {getattr(rig, 'spec', rig)!r}")
        from tactile_studio.rig.sim.rig import open_sim_rig

        self.rig = rig
        self.twin = open_sim_rig(rig.world.task.name, level=rig.level, seed=seed, effects=rig.effects)
        self.task = rig.task
        self.model_size = MODEL_SIZE
        if bounds_mm is None:
            bounds_mm = ContactProtocol().for_task(rig.task).bounds_mm
        self.action_bounds_mm = np.asarray(bounds_mm, dtype=float).reshape(3)
        # the data's random actions are uniform within the bounds: their std is bound / sqrt(3)
        self.action_std_mm = self.action_bounds_mm / math.sqrt(3.0)
        self.rollouts = 0  # plans played out so far

    def close(self) -> None:
        self.twin.close()

    def to_model_images(self, images) -> torch.Tensor:
        """RGB uint8 (N, H, W, 3) -> float (N, 3, h, w) in [0, 1], as the learned model takes them."""
        small = np.stack([to_model_image(np.asarray(im), MODEL_SIZE) for im in np.asarray(images)])
        return torch.from_numpy(small.astype(np.float32) / 255.0).permute(0, 3, 1, 2)

    def encode_context(self, context: torch.Tensor, past_actions_mm: torch.Tensor) -> dict:
        """The real rig's state now (the context frames are not needed)."""
        return {"sim": self.rig.sim_state()}

    def rollout(self, state: dict, actions_mm: torch.Tensor) -> torch.Tensor:
        """(N, H, 3) per-step actions, mm -> (N, H, 3, h, w) the frames the twin feels, in [0, 1]."""
        plans = actions_mm.detach().cpu().numpy().astype(float)
        n, horizon = plans.shape[:2]
        out = np.empty((n, horizon, *MODEL_SIZE, 3), np.float32)
        twin, stage = self.twin, self.twin.stage
        for i in range(n):
            twin.set_sim_state(state["sim"])
            for k in range(horizon):
                target = stage.limits.clip(np.asarray(stage.position_mm, dtype=float) + plans[i, k])
                stage.move_to(*target)
                out[i, k] = to_model_image(twin.sensor.read(), MODEL_SIZE)
            self.rollouts += 1
        return torch.from_numpy(out / 255.0).permute(0, 1, 4, 2, 3)


def oracle_controller(rig, config=None, *, rng: np.random.Generator, task: str | None = None):
    """A :class:`TactileMPC` named ``oracle`` planning through :class:`SimulatorModel` of ``rig``.

    ``config``: an MPCConfig (default: the registry's ``mpc_config("oracle")``, the paper's planner
    at :data:`ORACLE_BUDGET`). Gradient refinement needs a differentiable model and is refused.
    """
    from tactile_studio.control.mpc import TactileMPC
    from tactile_studio.control.registry import mpc_config

    config = config or mpc_config("oracle")
    if config.refine_steps:
        raise ConfigError("the oracle's model (the simulator) is not differentiable: refine_steps must be 0")
    controller = TactileMPC(SimulatorModel(rig), config, rng=rng, task=task or rig.task)
    controller.name = "oracle"
    return controller
