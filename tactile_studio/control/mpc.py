"""Tactile MPC: plan action sequences through the predictor with CEM, execute the first action.

Each step (paper, Sec. III; the authors' configs):

1. keep the last C real frames (the context) and the C-1 actions executed between them;
2. encode the context once, then let CEM score candidate sequences of ``H / action_repeat``
   planned actions, each held for ``action_repeat`` steps (5 x 3 for ball and stick,
   6 x 3 for the die), by rolling the predictor out over all H steps;
3. cost = sum over the H predicted frames of the pixel MSE to the goal image at the
   predictor's ``model_size``, the last frame weighted ``last_frame_weight`` (10, as in the
   authors' code), plus ``action_penalty`` times the plan's squared normalised actions (0,
   the paper's cost, unless set);
4. return the first action of the lowest-cost sequence, that sequence, its predicted frames,
   its cost and the replanning time.

CEM samples in normalised units (actions divided by the dataset's per-axis std, as the
authors), inside the bounds the model was trained on. The first control step sends a zero
action, as the authors did: it gives the model a second real context frame.

The predictor is anything with the interface of ``tactile_studio.model`` (see docs/control.md):
``context_frames``, ``model_size``, ``action_std_mm``, ``action_bounds_mm``,
``to_model_images``, ``encode_context`` and ``rollout``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from tactile_studio.control import MPC_PAPER, ControlStep, Observation
from tactile_studio.control.cem import CEM, CEMConfig, shift_plan
from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.rig.base import MODEL_SIZE
from tactile_studio.rig.images import to_model_image
from tactile_studio.tasks import task_spec


def default_threads(cpu_count: int | None = None) -> int:
    """Torch intra-op threads for planning: 1 on a machine with <= 2 cores, else half the cores.

    On a 2-core machine shared with other work, two intra-op threads fighting the other
    processes made one rollout 6x slower (810 ms vs 141 ms for 100 samples x 15 steps).
    """
    n = os.cpu_count() if cpu_count is None else cpu_count
    n = n or 1
    return 1 if n <= 2 else n // 2


def set_threads(threads: int | None = None) -> int:
    """``torch.set_num_threads`` to ``threads`` (None: :func:`default_threads`); returns the count set."""
    n = default_threads() if threads is None else threads
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"the torch thread count must be a positive integer, got {n!r}")
    torch.set_num_threads(n)
    return n


@dataclass(frozen=True)
class MPCConfig:
    """Tactile MPC settings (defaults: the paper and the authors' code)."""

    horizon: int | None = None  # H predicted steps; None: the task's (15 ball/stick, 18 die)
    action_repeat: int = 3  # each planned action is held this many steps, as in the data
    # The paper's CEM (3 x 100, 10 elites, full covariance, 1.5-std truncation) but a smaller
    # initial std: with std 1 (= the data's ~3.5 mm per step) the 15-step samples random-walk
    # the contact ~20 mm and the pixel cost goes flat; 0.5 on held-out goals, with the fake
    # predictor and with the bundled ball model (median L2 0.44 mm vs 0.57 at 0.3 and 0.78 at
    # 1.0 on 6 goals; docs/control.md).
    cem: CEMConfig = field(default_factory=lambda: CEMConfig(init_std=0.5))
    last_frame_weight: float = 10.0  # authors' code: the final predicted frame counts 10x
    zero_first_action: bool = True  # authors: the first control step sends a zero action
    warm_start: bool = False  # iCEM: start CEM from the shifted previous mean (authors: no)
    plan_z: bool = True  # plan the z displacement too (False: z actions are 0, depth is held)
    action_bounds_mm: tuple[float, float, float] | None = None  # +- per axis; None: the predictor's
    batch_size: int | None = None  # samples per rollout call; None: all at once
    # Gradient refinement after CEM (CEM-GD, Bharadhwaj et al. 2020; not in the paper): the
    # predictor is differentiable, so the best CEM sequences are polished by Adam on the same
    # cost before the first action is taken. 0 steps: the paper's planner.
    refine_steps: int = 0  # control.MPC_PLUS has the tuned value
    refine_lr: float = 0.05  # Adam step in normalised action units (0.1 was worse on the ball)
    refine_top: int = 4  # how many of the best CEM samples are refined (one batch)
    # Control-effort penalty (not in the paper): cost += action_penalty * the sum of the squared
    # planned actions (normalised units). Near the goal the pixel cost is flat to within the
    # model's precision, so without it the first action is almost free and MPC jitters by
    # 0.1-0.2 mm around the goal. 0: the paper's cost; control.MPC_PLUS has the tuned value.
    action_penalty: float = 0.0
    # Output-disturbance correction (offset-free MPC; not in the paper): before the cost, add
    # (the frame now - the model's prediction of it after a zero action) to every predicted
    # frame, so that a static error of the model (blur, a sub-pixel offset) is not planned away.
    offset_correction: bool = False

    def __post_init__(self) -> None:
        if self.horizon is not None and (not isinstance(self.horizon, int) or self.horizon < 1):
            raise ConfigError(f"MPCConfig.horizon must be a positive integer or None, got {self.horizon!r}")
        if not isinstance(self.action_repeat, int) or self.action_repeat < 1:
            raise ConfigError(f"MPCConfig.action_repeat must be a positive integer, got {self.action_repeat!r}")
        if self.horizon is not None and self.horizon % self.action_repeat:
            raise ConfigError(f"MPCConfig.horizon ({self.horizon}) must be a multiple of action_repeat "
                              f"({self.action_repeat})")
        if not self.last_frame_weight >= 0:
            raise ConfigError(f"MPCConfig.last_frame_weight must be >= 0, got {self.last_frame_weight!r}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ConfigError(f"MPCConfig.batch_size must be positive or None, got {self.batch_size!r}")
        for name in ("refine_steps", "refine_top"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "refine_steps" else 1):
                raise ConfigError(f"MPCConfig.{name} must be a {'non-negative' if name == 'refine_steps' else 'positive'}"
                                  f" integer, got {v!r}")
        if not (isinstance(self.refine_lr, (int, float)) and self.refine_lr > 0):
            raise ConfigError(f"MPCConfig.refine_lr must be a positive number, got {self.refine_lr!r}")
        if not (isinstance(self.action_penalty, (int, float)) and 0 <= self.action_penalty < float("inf")):
            raise ConfigError(f"MPCConfig.action_penalty must be a finite number >= 0, got {self.action_penalty!r}")

    def overridden(self, *, cem: dict | None = None, **fields) -> MPCConfig:
        """This config with some fields and CEM settings changed; ``None`` values are ignored.

        Every front end (the ``mpc`` and ``bench`` commands, the studio) builds its config
        this way, from ``MPCConfig()``, so none of them falls back to :class:`CEMConfig`'s
        own defaults, which are the paper's and not the tuned ones above.
        """
        cem_changes = {k: v for k, v in (cem or {}).items() if v is not None}
        changes = {k: v for k, v in fields.items() if v is not None}
        if cem_changes:
            changes["cem"] = dataclasses.replace(self.cem, **cem_changes)
        return dataclasses.replace(self, **changes) if changes else self

    def horizon_for(self, task: str | None) -> int:
        return self.horizon if self.horizon is not None else task_spec(task).horizon


def frame_weights(horizon: int, last_frame_weight: float) -> np.ndarray:
    """(H,) the cost weight of each predicted frame: 1, ..., 1, ``last_frame_weight``."""
    w = np.ones(horizon)
    w[-1] = last_frame_weight
    return w


class TactileMPC:
    """The deep tactile MPC controller.

    Args:
        predictor: the action-conditioned video predictor (interface in the module docstring).
        config: settings.
        rng: the generator CEM samples from.
        task: the task name, for the default horizon (default: ``predictor.task``).
    """

    def __init__(self, predictor, config: MPCConfig | None = None, *, rng: np.random.Generator,
                 task: str | None = None):
        self.predictor = predictor
        self.config = config or MPCConfig()
        paper = all(getattr(self.config, k) == v for k, v in MPC_PAPER.items())
        self.name = "mpc" if paper else "mpc_plus"  # the controller's name in runs
        self.task = task if task is not None else getattr(predictor, "task", None)
        self.horizon = self.config.horizon_for(self.task)  # H
        if self.horizon % self.config.action_repeat:
            raise ConfigError(f"the horizon {self.horizon} is not a multiple of action_repeat "
                              f"{self.config.action_repeat}")
        self.blocks = self.horizon // self.config.action_repeat  # planned actions
        self.context_frames = int(predictor.context_frames)  # C
        self.std_mm = np.asarray(predictor.action_std_mm, dtype=float).reshape(3)
        if np.any(self.std_mm <= 0):
            raise ConfigError(f"predictor.action_std_mm must be positive, got {self.std_mm}")
        bounds = self.config.action_bounds_mm or predictor.action_bounds_mm
        self.bounds_mm = np.asarray(bounds, dtype=float).reshape(3)
        self.weights = frame_weights(self.horizon, self.config.last_frame_weight)
        self.planner = CEM(self.config.cem, rng)
        self._goal: torch.Tensor | None = None
        self._frames: list[np.ndarray] = []  # each (3, 48, 64) float32 in [0, 1]
        self._actions: list[np.ndarray] = []  # executed actions between the frames, (3,) mm
        self._prev_mean: np.ndarray | None = None  # (blocks, 3) normalised
        self._offset: torch.Tensor | None = None  # (3, h, w): offset_correction's frame offset

    # ------------------------------------------------------------------ state
    def reset(self, goal: np.ndarray, background: np.ndarray | None = None) -> None:
        """Start a run toward ``goal`` (RGB uint8 (H, W, 3), any size). The background is unused."""
        goal = np.asarray(goal)
        if goal.ndim != 3 or goal.shape[2] != 3 or goal.dtype != np.uint8:
            raise ConfigError(f"the goal must be an RGB uint8 image (H, W, 3), got {goal.dtype} {goal.shape}")
        with torch.no_grad():
            self._goal = self.predictor.to_model_images(goal[None]).float()  # (1, 3, h, w)
        self._frames, self._actions, self._prev_mean, self._offset = [], [], None, None

    def _observe(self, obs: Observation) -> None:
        frame = to_model_image(np.asarray(obs.frame), MODEL_SIZE).astype(np.float32) / 255.0
        if self._frames:
            executed = np.zeros(3) if obs.executed_mm is None else np.asarray(obs.executed_mm, dtype=float)
            self._actions.append(executed.reshape(3))
        self._frames.append(frame.transpose(2, 0, 1))  # (48, 64, 3) -> (3, 48, 64)
        keep = self.context_frames
        self._frames = self._frames[-keep:]
        self._actions = self._actions[-(keep - 1):] if keep > 1 else []

    def context(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The model's inputs now: context (1, C, 3, 48, 64) and past actions (1, C-1, 3) mm.

        Before C real frames exist, the earliest frame is repeated with zero actions
        between the copies (a still sensor sees a still image).
        """
        c = self.context_frames
        frames = [self._frames[0]] * (c - len(self._frames)) + self._frames
        actions = [np.zeros(3)] * (c - 1 - len(self._actions)) + self._actions
        ctx = torch.from_numpy(np.stack(frames)[None].astype(np.float32))  # (1, C, 3, 48, 64)
        past = torch.from_numpy(np.asarray(actions, dtype=np.float32).reshape(1, c - 1, 3))  # (1, C-1, 3)
        return ctx, past

    # ------------------------------------------------------------------ planning
    def to_steps_mm(self, normalised: np.ndarray) -> np.ndarray:
        """(N, blocks, 3) normalised planned actions -> (N, H, 3) per-step actions in mm."""
        mm = normalised * self.std_mm  # (N, blocks, 3)
        if not self.config.plan_z:
            mm = mm.copy()
            mm[..., 2] = 0.0
        return np.repeat(mm, self.config.action_repeat, axis=1)  # (N, H, 3)

    def act(self, obs: Observation) -> ControlStep:
        """Plan from the newest observation and return the first action of the best plan."""
        if self._goal is None:
            raise ConfigError("TactileMPC.act() before reset(goal)")
        self._observe(obs)
        if self.config.zero_first_action and obs.step == 0:
            return ControlStep(action_mm=np.zeros(3), info={"zero_first_action": True})
        t0 = time.perf_counter()
        best = {"cost": np.inf, "frames": None, "plan": None}
        bound = self.bounds_mm / self.std_mm  # (3,) normalised
        with torch.no_grad():
            ctx, past = self.context()
            device = self._goal.device
            state = self.predictor.encode_context(ctx.to(device), past.to(device))
            self._offset = self._frame_offset(state, obs) if self.config.offset_correction else None

            def cost_fn(normalised: np.ndarray) -> np.ndarray:
                costs, frames = self._costs(state, torch.from_numpy(normalised.astype(np.float32)).to(device))
                costs = costs.cpu().numpy().astype(float)  # (N,)
                i = int(np.argmin(costs))
                if costs[i] < best["cost"]:  # keep the frames of the best sample seen: no extra rollout
                    best.update(cost=float(costs[i]), frames=frames[i].clone(), plan=normalised[i].copy())
                return costs

            init = None
            if self.config.warm_start and self._prev_mean is not None:
                init = self._prev_mean  # already moved one step on (see _shift_fraction)
            result = self.planner.optimize(cost_fn, horizon=self.blocks, dim=3, lower=-bound, upper=bound,
                                           init_mean=init)
        if best["plan"] is None:  # no sample had a finite cost: NaN weights, or a model that diverged
            raise RecordingError("the model's predictions are not finite (NaN or infinite costs for every "
                                 f"one of {result.evaluations} plans): its weights are broken; retrain it or "
                                 "choose another --model")
        cem_cost = float(result.best_cost)
        if self.config.refine_steps:
            self._refine(state, result.top[: self.config.refine_top], bound, best)
        self._prev_mean = self._shift_fraction(result.mean)
        plan_mm = self.to_steps_mm(best["plan"][None])[0]  # (H, 3)
        predicted = None
        if best["frames"] is not None:
            predicted = (best["frames"].clamp(0, 1).permute(0, 2, 3, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
        return ControlStep(action_mm=plan_mm[0].copy(), plan_mm=plan_mm, predicted=predicted,
                           cost=float(best["cost"]), replan_s=time.perf_counter() - t0,
                           info={"cem_costs": result.iteration_costs, "cem_cost": cem_cost,
                                 "evaluations": result.evaluations})

    def _frame_offset(self, state, obs: Observation) -> torch.Tensor:
        """(3, h, w): the frame now minus the model's prediction of the next frame after a zero
        action (a still sensor sees a still image): the model's static error here."""
        device = self._goal.device
        now = self.predictor.to_model_images(np.asarray(obs.frame)[None]).float().to(device)[0]
        still = self.predictor.rollout(state, torch.zeros(1, 1, 3, device=device))[0, 0]
        return now - still

    def _costs(self, state: dict, normalised: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, blocks, 3) normalised plans -> their costs (N,) and predicted frames (N, H, 3, h, w).

        The frames are the model's own; with ``offset_correction`` the cost sees them plus the
        frame offset.

        Differentiable in ``normalised`` when called with gradients enabled.
        """
        if not self.config.plan_z:
            normalised = normalised * torch.tensor([1.0, 1.0, 0.0], device=normalised.device)
        mm = normalised * torch.from_numpy(self.std_mm.astype(np.float32)).to(normalised.device)
        steps = torch.repeat_interleave(mm, self.config.action_repeat, dim=1)  # (N, H, 3)
        batch = self.config.batch_size
        chunks = [steps] if batch is None else torch.split(steps, batch)
        frames = torch.cat([self.predictor.rollout(state, chunk) for chunk in chunks])  # (N, H, 3, h, w)
        seen = frames if self._offset is None else frames + self._offset
        mse = ((seen - self._goal[:, None]) ** 2).mean(dim=(2, 3, 4))  # (N, H)
        weights = torch.from_numpy(self.weights.astype(np.float32)).to(mse.device)
        cost = (mse * weights).sum(dim=1)
        if self.config.action_penalty:
            cost = cost + self.config.action_penalty * (normalised ** 2).sum(dim=(1, 2))
        return cost, frames

    def _refine(self, state: dict, starts: np.ndarray, bound: np.ndarray, best: dict) -> None:
        """Polish ``starts`` (K, blocks, 3) by Adam on the cost through the predictor; update ``best``.

        The predictor's weights are not touched (gradients are taken for the plans only), and
        plans are kept inside the bounds after every step.
        """
        device = self._goal.device
        lim = torch.from_numpy(bound.astype(np.float32)).to(device)
        x = torch.from_numpy(starts.astype(np.float32)).to(device).requires_grad_(True)
        opt = torch.optim.Adam([x], lr=self.config.refine_lr)
        for k in range(self.config.refine_steps + 1):
            with torch.enable_grad():
                costs, frames = self._costs(state, x)
                i = int(torch.argmin(costs))
                if float(costs[i].detach()) < best["cost"]:
                    best.update(cost=float(costs[i].detach()), frames=frames[i].detach().clone(),
                                plan=x[i].detach().cpu().numpy().astype(float))
                if k == self.config.refine_steps:
                    break
                (grad,) = torch.autograd.grad(costs.sum(), x)
            opt.zero_grad()
            x.grad = grad
            opt.step()
            with torch.no_grad():
                x.copy_(torch.maximum(torch.minimum(x, lim), -lim))

    def _shift_fraction(self, mean: np.ndarray) -> np.ndarray:
        """The mean as it would look one step later, at block resolution.

        One executed step is 1/action_repeat of a block: expand to steps, drop the first
        (:func:`shift_plan`), pad with the last, and average back into blocks.
        """
        r = self.config.action_repeat
        steps = np.repeat(mean, r, axis=0)  # (H, 3)
        steps = shift_plan(steps, 1)
        return steps.reshape(self.blocks, r, 3).mean(axis=1)
