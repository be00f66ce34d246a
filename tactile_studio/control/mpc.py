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
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from tactile_studio.control import MPC_PAPER, ControlStep, Observation
from tactile_studio.control.cem import CEM, CEMConfig, PlanningStopped, shift_plan
from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.rig.base import MODEL_SIZE
from tactile_studio.rig.contact import ContactProtocol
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
    # How a predicted frame off the object is scored (not in the paper). "image": by its pixel
    # MSE like any other (the paper's cost). Near the goal that makes a lift expensive; far from
    # it, the air is cheaper than a wrong contact (one imprint missing instead of two
    # misplaced), and the oracle, a perfect model, lifts and stays up (docs/control.md). "hold":
    # a frame before the last that the model shows off the object (its change from the
    # no-contact background under the contact test's CONTACT_DEVIATION) costs what the frame now
    # costs, as if the finger had held still, and a last frame off the object costs at least
    # that: a lift is neither free nor forbidden, only where it lands counts. (It does not free
    # a finger already in the air: then the frame now is the air too; docs/control.md.)
    off_contact: str = "image"
    # CEM's initial std of the z component, normalised units (None: cem.init_std, as x and y).
    # The data's executed z actions have a small std (the stick's 0.88 mm: most are clipped to the
    # window around contact), so at the shared 0.5 a sampled step moves 0.44 mm in z and a plan
    # almost never rises the 1.5-3 mm a lift off the object takes.
    init_std_z: float | None = None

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
        if self.init_std_z is not None and not (isinstance(self.init_std_z, (int, float)) and self.init_std_z > 0):
            raise ConfigError(f"MPCConfig.init_std_z must be a positive number or None, got {self.init_std_z!r}")
        if self.off_contact not in ("image", "hold"):
            raise ConfigError(f"MPCConfig.off_contact must be 'image' or 'hold', got {self.off_contact!r}")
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


CONTACT_DEVIATION = ContactProtocol.contact_deviation  # levels: the contact test's image threshold


def off_contact(frames: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """(N, H, 3, h, w) frames in [0, 1] -> (N, H) bool: the frame shows no contact.

    The contact test's image measure (:func:`tactile_studio.rig.guard_config.deviation`) on the
    model's frames: the largest channel's change from the background, its 99th percentile
    under CONTACT_DEVIATION levels.
    """
    change = (frames - background[:, None]).abs().amax(dim=2).flatten(2) * 255.0  # (N, H, h*w)
    return torch.quantile(change, 0.99, dim=2) < CONTACT_DEVIATION


AHEAD_SLICE = 25  # plans per rollout while planning ahead (100 in one rollout: ~0.1 s on one core)


@dataclass
class _Search:
    """What one search (CEM, then the refinement) found.

    ``best``: the lowest-cost plan seen (normalised, (blocks, 3)), its cost and predicted
    frames; ``top``: (K, blocks, 3) the best plans, refined ones first; ``mean``, ``std``:
    CEM's final distribution; ``iterations``, ``refined``: the CEM iterations and refinement
    steps that finished.
    """

    best: dict
    cem_cost: float
    top: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    iterations: int
    refined: int
    iteration_costs: list[float]
    evaluations: int


@dataclass
class _Speculation:
    """A search :meth:`TactileMPC.plan_ahead` ran from a predicted frame, for control step ``step``."""

    step: int
    search: _Search
    seconds: float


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
        # Planning ahead (plan_ahead) needs a model that predicts from frames; the oracle's
        # simulator reads the rig's state instead, which is moving while the next step is planned.
        self.pipelines = bool(getattr(predictor, "predicts_from_frames", True))
        self._speculation: _Speculation | None = None
        self._step_acted = -1  # the step of the newest observation act() was given
        self._background: torch.Tensor | None = None  # (1, 3, h, w) the no-contact frame
        self._hold_cost: torch.Tensor | None = None  # off_contact="hold": the frame now's MSE to the goal

    # ------------------------------------------------------------------ state
    def reset(self, goal: np.ndarray, background: np.ndarray | None = None) -> None:
        """Start a run toward ``goal`` (RGB uint8 (H, W, 3), any size). The no-contact
        ``background`` is needed by ``off_contact="hold"`` only."""
        goal = np.asarray(goal)
        if goal.ndim != 3 or goal.shape[2] != 3 or goal.dtype != np.uint8:
            raise ConfigError(f"the goal must be an RGB uint8 image (H, W, 3), got {goal.dtype} {goal.shape}")
        if self.config.off_contact == "hold" and background is None:
            raise ConfigError("off_contact='hold' needs the sensor's no-contact background to tell a lifted frame")
        with torch.no_grad():
            self._goal = self.predictor.to_model_images(goal[None]).float()  # (1, 3, h, w)
            self._background = None if background is None else \
                self.predictor.to_model_images(np.asarray(background)[None]).float()
        self._frames, self._actions, self._prev_mean, self._offset = [], [], None, None
        self._speculation, self._step_acted = None, -1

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
        return self._context_of(self._frames, self._actions)

    def _context_of(self, frames: list[np.ndarray], actions: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.context_frames
        frames = [frames[0]] * (c - len(frames)) + list(frames)
        actions = [np.zeros(3)] * (c - 1 - len(actions)) + list(actions)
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
        """Plan from the newest observation and return the first action of the best plan.

        After :meth:`plan_ahead` planned this step from a predicted frame, the plan is corrected
        with the real one instead (see there): the same budget, only what was left of it is
        spent now.
        """
        if self._goal is None:
            raise ConfigError("TactileMPC.act() before reset(goal)")
        self._observe(obs)
        self._step_acted = obs.step
        speculation, self._speculation = self._speculation, None
        if self.config.zero_first_action and obs.step == 0:
            return ControlStep(action_mm=np.zeros(3), info={"zero_first_action": True})
        t0 = time.perf_counter()
        with torch.no_grad():
            ctx, past = self.context()
            device = self._goal.device
            state = self.predictor.encode_context(ctx.to(device), past.to(device))
            self._offset = self._frame_offset(state, obs) if self.config.offset_correction else None
            self._hold_cost = self._cost_of_holding(ctx[0, -1].to(device))
        if speculation is not None and speculation.step == obs.step:
            return self._corrected(state, speculation, t0)
        init = self._prev_mean if self.config.warm_start else None  # already moved one step on
        search = self._search(state, init_mean=init)
        self._prev_mean = self._shift_fraction(search.mean)
        return self._answer(search, time.perf_counter() - t0)

    # ------------------------------------------------------------------ pipelining
    def plan_ahead(self, action_mm, arrived: threading.Event) -> None:
        """Plan the next step while ``action_mm`` executes (the runner calls it in a worker thread).

        The model predicts the frame ``action_mm`` leads to, and the search runs from a context
        ending in that frame, as if it had been seen. It stops before its next slice of
        AHEAD_SLICE plans once ``arrived`` is set (the real frame is there), keeping what its
        finished CEM iterations and refinement steps found. The next :meth:`act` then re-scores
        those plans with the real frame and spends the rest of the budget (the CEM iterations
        and refinement steps not finished here) from the real frame. A model that cannot
        predict from frames (the oracle's simulator) does not plan ahead.
        """
        self._speculation = None
        if not self.pipelines or self._goal is None or not self._frames:
            return
        t0 = time.perf_counter()
        action = np.asarray(action_mm, dtype=float).reshape(3)
        with torch.no_grad():
            ctx, past = self.context()
            device = self._goal.device
            state = self.predictor.encode_context(ctx.to(device), past.to(device))
            step = torch.from_numpy(action.astype(np.float32)).to(device).view(1, 1, 3)
            predicted = self.predictor.rollout(state, step)[0, 0].clamp(0, 1)[None]  # (1, 3, h, w)
            predicted = torch.nn.functional.interpolate(predicted, size=MODEL_SIZE, mode="nearest")[0]
            frames = (self._frames + [predicted.cpu().numpy().astype(np.float32)])[-self.context_frames:]
            actions = (self._actions + [action])[-(self.context_frames - 1):] if self.context_frames > 1 else []
            ctx, past = self._context_of(frames, actions)
            ahead = self.predictor.encode_context(ctx.to(device), past.to(device))
            self._hold_cost = self._cost_of_holding(ctx[0, -1].to(device))
        init = self._prev_mean if self.config.warm_start else None
        try:
            search = self._search(ahead, init_mean=init, stop=arrived.is_set)
        except PlanningStopped:  # the real frame came before one CEM iteration finished
            return
        self._speculation = _Speculation(step=self._step_acted + 1, search=search,
                                         seconds=time.perf_counter() - t0)

    def _corrected(self, state: dict, speculation: _Speculation, t0: float) -> ControlStep:
        """The step :meth:`plan_ahead` planned, corrected with the real frame (``state``)."""
        cfg, ahead = self.config, speculation.search
        candidates = np.concatenate([ahead.top, ahead.mean[None]])  # (K, blocks, 3) normalised
        left = cfg.cem.iterations - ahead.iterations
        search = self._search(state, candidates=candidates, init_mean=ahead.mean, init_std=ahead.std,
                              iterations=left, refine_steps=cfg.refine_steps - ahead.refined)
        self._prev_mean = self._shift_fraction(search.mean)
        answer = self._answer(search, time.perf_counter() - t0)
        answer.info.update(pipelined=True, ahead_s=speculation.seconds, ahead_iterations=ahead.iterations,
                           ahead_refined=ahead.refined, cem_costs=ahead.iteration_costs + search.iteration_costs,
                           evaluations=ahead.evaluations + search.evaluations)
        return answer

    # ------------------------------------------------------------------ the search
    def _search(self, state: dict, *, candidates: np.ndarray | None = None, init_mean: np.ndarray | None = None,
                init_std: np.ndarray | None = None, iterations: int | None = None, refine_steps: int | None = None,
                stop=None) -> _Search:
        """CEM, then the gradient refinement, from ``state``: the planner's whole search.

        Args:
            candidates: (K, blocks, 3) plans scored first, in one batch (a correction's plans).
            init_mean, init_std: CEM's start (default: zeros and the config's std).
            iterations: CEM iterations (default: the config's; 0: none).
            refine_steps: refinement steps (default: the config's).
            stop: checked before every rollout; True raises :class:`PlanningStopped` inside CEM
                (it keeps its finished iterations) and ends the refinement.
        """
        cfg = self.config
        iterations = cfg.cem.iterations if iterations is None else iterations
        refine_steps = cfg.refine_steps if refine_steps is None else refine_steps
        if init_std is None and cfg.init_std_z is not None:
            init_std = np.full((self.blocks, 3), cfg.cem.init_std)
            init_std[:, 2] = cfg.init_std_z
        best = {"cost": np.inf, "frames": None, "plan": None}
        bound = self.bounds_mm / self.std_mm  # (3,) normalised
        device = self._goal.device
        pool, pool_costs = np.empty((0, self.blocks, 3)), np.empty(0)

        def cost_fn(normalised: np.ndarray) -> np.ndarray:
            # Planning ahead checks for the real frame between slices of AHEAD_SLICE plans, so
            # that it stops within a fraction of a rollout of it arriving.
            parts = [normalised] if stop is None else np.array_split(normalised, -(-len(normalised) // AHEAD_SLICE))
            scored = []
            for part in parts:
                if stop is not None and stop():
                    raise PlanningStopped
                scored.append(self._costs(state, torch.from_numpy(part.astype(np.float32)).to(device)))
            costs = torch.cat([c for c, _ in scored]).cpu().numpy().astype(float)  # (N,)
            frames = torch.cat([f for _, f in scored])
            i = int(np.argmin(costs))
            if costs[i] < best["cost"]:  # keep the frames of the best sample seen: no extra rollout
                best.update(cost=float(costs[i]), frames=frames[i].clone(), plan=normalised[i].copy())
            return costs

        with torch.no_grad():
            if candidates is not None:
                pool = np.clip(np.asarray(candidates, dtype=float), -bound, bound)
                pool_costs = cost_fn(pool)
            if iterations:
                planner = self.planner if iterations == cfg.cem.iterations else CEM(
                    dataclasses.replace(cfg.cem, iterations=iterations), self.planner.rng)
                result = planner.optimize(cost_fn, horizon=self.blocks, dim=3, lower=-bound, upper=bound,
                                          init_mean=init_mean, init_std=init_std)
                pool = np.concatenate([pool, result.top])
                pool_costs = np.concatenate([pool_costs, result.top_costs])
                mean, std, history, evals = result.mean, result.std, result.iteration_costs, result.evaluations
            else:
                mean = np.zeros((self.blocks, 3)) if init_mean is None else np.asarray(init_mean, dtype=float)
                std = np.full((self.blocks, 3), cfg.cem.init_std) if init_std is None else np.asarray(init_std)
                history, evals = [], 0
        evals += 0 if candidates is None else len(candidates)
        if best["plan"] is None:  # no sample had a finite cost: NaN weights, or a model that diverged
            raise RecordingError("the model's predictions are not finite (NaN or infinite costs for every "
                                 f"one of {max(evals, 1)} plans): its weights are broken; retrain it or "
                                 "choose another --model")
        cem_cost = float(best["cost"])
        order = np.argsort(pool_costs, kind="stable")[: cfg.cem.elites]
        top = pool[order]
        refined = 0
        if refine_steps > 0:
            polished, refined = self._refine(state, top[: cfg.refine_top], bound, best, steps=refine_steps, stop=stop)
            if refined:
                top = np.concatenate([polished, top])
        return _Search(best=best, cem_cost=cem_cost, top=top, mean=mean, std=std, iterations=len(history),
                       refined=refined, iteration_costs=history, evaluations=evals)

    def _answer(self, search: _Search, seconds: float) -> ControlStep:
        """The control step of a finished search: its best plan's first action."""
        best = search.best
        plan_mm = self.to_steps_mm(best["plan"][None])[0]  # (H, 3)
        predicted = None
        if best["frames"] is not None:
            predicted = (best["frames"].clamp(0, 1).permute(0, 2, 3, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
        return ControlStep(action_mm=plan_mm[0].copy(), plan_mm=plan_mm, predicted=predicted,
                           cost=float(best["cost"]), replan_s=seconds,
                           info={"cem_costs": search.iteration_costs, "cem_cost": search.cem_cost,
                                 "evaluations": search.evaluations})

    def _cost_of_holding(self, frame: torch.Tensor) -> torch.Tensor | None:
        """off_contact="hold": the MSE to the goal of ``frame`` (3, 48, 64), the frame now (with
        the offset correction, as predicted frames are seen); else None."""
        if self.config.off_contact != "hold":
            return None
        now = torch.nn.functional.interpolate(frame[None], size=tuple(self._goal.shape[-2:]), mode="area")[0]
        seen = now if self._offset is None else now + self._offset
        return ((seen - self._goal[0]) ** 2).mean()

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
        if self.config.off_contact == "hold" and self._hold_cost is not None:
            off = off_contact(frames, self._background)  # (N, H)
            held = torch.where(off[:, :-1], self._hold_cost, mse[:, :-1])  # before the last: as holding still
            last = torch.where(off[:, -1], torch.maximum(mse[:, -1], self._hold_cost), mse[:, -1])  # never cheaper
            mse = torch.cat([held, last[:, None]], dim=1)
        weights = torch.from_numpy(self.weights.astype(np.float32)).to(mse.device)
        cost = (mse * weights).sum(dim=1)
        if self.config.action_penalty:
            cost = cost + self.config.action_penalty * (normalised ** 2).sum(dim=(1, 2))
        return cost, frames

    def _refine(self, state: dict, starts: np.ndarray, bound: np.ndarray, best: dict, *, steps: int,
                stop=None) -> tuple[np.ndarray, int]:
        """Polish ``starts`` (K, blocks, 3) by ``steps`` Adam steps on the cost through the predictor;
        update ``best``. Returns the polished plans and how many steps were taken (fewer once
        ``stop()`` is True).

        The predictor's weights are not touched (gradients are taken for the plans only), and
        plans are kept inside the bounds after every step.
        """
        device = self._goal.device
        lim = torch.from_numpy(bound.astype(np.float32)).to(device)
        x = torch.from_numpy(starts.astype(np.float32)).to(device).requires_grad_(True)
        opt = torch.optim.Adam([x], lr=self.config.refine_lr)
        done = 0
        for k in range(steps + 1):
            if stop is not None and stop():
                break
            with torch.enable_grad():
                costs, frames = self._costs(state, x)
                i = int(torch.argmin(costs))
                if float(costs[i].detach()) < best["cost"]:
                    best.update(cost=float(costs[i].detach()), frames=frames[i].detach().clone(),
                                plan=x[i].detach().cpu().numpy().astype(float))
                if k == steps:
                    break
                (grad,) = torch.autograd.grad(costs.sum(), x)
            opt.zero_grad()
            x.grad = grad
            opt.step()
            done = k + 1
            with torch.no_grad():
                x.copy_(torch.maximum(torch.minimum(x, lim), -lim))
        return x.detach().cpu().numpy().astype(float), done

    def _shift_fraction(self, mean: np.ndarray) -> np.ndarray:
        """The mean as it would look one step later, at block resolution.

        One executed step is 1/action_repeat of a block: expand to steps, drop the first
        (:func:`shift_plan`), pad with the last, and average back into blocks.
        """
        r = self.config.action_repeat
        steps = np.repeat(mean, r, axis=0)  # (H, 3)
        steps = shift_plan(steps, 1)
        return steps.reshape(self.blocks, r, 3).mean(axis=1)
