"""The paper's hand-designed baseline: move along the vector between pressure centres.

Pressure centre = the centroid of the squared difference to a blank (no-contact) frame
(:func:`tactile_studio.rig.images.pressure_centroid_px`), computed on the 48x64 model
image for the goal and for the current frame alike. With ``error = goal_centroid -
current_centroid`` (model pixels, x right, y up), each step the sensor moves in x/y by:

- ``mode="fixed"`` (the paper's baseline, the default): a fixed length along the unit
  vector, ``sign * step_mm * error / |error|``. The paper: "the baseline commands an
  action along the vector from the current estimated contact position to its estimated
  position in the goal image. The step length is tuned to achieve the maximum control
  performance."
- ``mode="proportional"`` (a stronger variant, not in the paper): ``gain_mm_per_px *
  error``, clipped to ``max_step_mm`` in length; it slows down near the goal instead of
  stepping over it.

Either way z is held (the runner's depth band keeps the contact), the sensor stays put
inside ``deadband_px`` of the goal centroid, and it moves ``search_dz_mm`` down when no
contact is visible. The image axes follow the sensor convention of docs/architecture.md:
columns grow with +x, rows with -y.

How the contact moves in the image when the sensor moves differs per task, so the
direction is a signed per-task constant: a ball rolling under the gel moves half as far
as the sensor in the world, i.e. its contact moves *opposite* to the sensor in the image
at half the sensor's speed (gain about -1 mm per model pixel of 0.5 mm); the stick cap is
dragged along with the sensor and slips, so its contact also moves opposite. The
constants in the task registry (:class:`tactile_studio.tasks.CentroidTuning`: sign and step length) and its gain
(proportional) were chosen by grid searches on held-out goals (``tactile-studio bench
--tune-centroid [--mode fixed|proportional]``; see docs/control.md for the numbers).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from tactile_studio.control import ControlStep, Observation
from tactile_studio.errors import ConfigError
from tactile_studio.rig.base import MODEL_SIZE
from tactile_studio.rig.images import pressure_centroid_px, to_model_image
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL
from tactile_studio.tasks import task_spec

MODES = ("fixed", "proportional")
# The tuned settings per task and simulator level live in the task registry
# (tactile_studio.tasks: CentroidTuning), found by grid searches on held-out goals
# (`tactile-studio bench --tune-centroid --task all --level LEVEL`, docs/control.md).
# Sign -1: the sensor moves against the image error (the contact moves opposite to it).
STEP_GRID = (0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)  # mm, tried with both signs by --tune-centroid
GAIN_GRID = (-2.0, -1.5, -1.0, -0.75, -0.5, -0.25, 0.25, 0.5, 1.0)  # what --tune-centroid tries
NAMES = {"fixed": "centroid", "proportional": "centroid_p"}  # the controller's name in runs and the benchmark


@dataclass(frozen=True)
class CentroidConfig:
    """The baseline's settings."""

    mode: str = "fixed"  # "fixed": the paper's fixed step length; "proportional": gain * error
    step_mm: float = 0.5  # fixed: the x/y step length (tuned: tasks.CentroidTuning)
    sign: int = -1  # fixed: +1 moves the sensor along the image error, -1 against it
    gain_mm_per_px: float = -1.0  # proportional: signed step length per pixel of error (tuned: tasks.CentroidTuning)
    max_step_mm: float = 6.0  # longest x/y step, the data's action bound
    deadband_px: float = 0.25  # closer than this to the goal centroid: stay
    floor_frac: float = 0.1  # energy below this fraction of the peak is ignored (sensor noise)
    search_dz_mm: float = -0.2  # no contact visible: move down this much to find it again

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"CentroidConfig.mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        for name in ("step_mm", "gain_mm_per_px", "max_step_mm", "deadband_px", "floor_frac", "search_dz_mm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"CentroidConfig.{name} must be a finite number, got {v!r}")
        if self.sign not in (-1, 1) or isinstance(self.sign, bool):
            raise ConfigError(f"CentroidConfig.sign must be +1 or -1, got {self.sign!r}")
        if self.step_mm <= 0:
            raise ConfigError(f"CentroidConfig.step_mm must be positive, got {self.step_mm!r}")
        if self.max_step_mm <= 0:
            raise ConfigError(f"CentroidConfig.max_step_mm must be positive, got {self.max_step_mm!r}")
        if not 0 <= self.floor_frac < 1:
            raise ConfigError(f"CentroidConfig.floor_frac must be in [0, 1), got {self.floor_frac!r}")

    @classmethod
    def for_task(cls, task: str | None, mode: str = "fixed", *, level: str | None = None,
                 **overrides) -> CentroidConfig:
        """The tuned config of a task in ``mode``, tuned on the simulator ``level`` (default:
        the default level, the closer to hardware); None (no task named): the generic tuning.
        An unknown task is a ConfigError."""
        t = task_spec(task).tuning(level or DEFAULT_LEVEL)
        tuned = {"sign": t.sign, "step_mm": t.step_mm} if mode == "fixed" else {"gain_mm_per_px": t.gain_mm_per_px}
        return cls(mode=mode, **{**tuned, **overrides})

    @property
    def name(self) -> str:
        """``centroid`` (fixed, the paper's baseline) or ``centroid_p`` (proportional)."""
        return NAMES[self.mode]


def centroid_xy_px(frame: np.ndarray, background: np.ndarray, floor_frac: float) -> np.ndarray | None:
    """(2,) the pressure centre in model pixels as (x right, y up) from the image centre, or None."""
    c = pressure_centroid_px(frame, background, floor_frac=floor_frac)  # (col, row)
    if c is None:
        return None
    h, w = frame.shape[:2]
    return np.array([c[0] - (w - 1) / 2, (h - 1) / 2 - c[1]])


class CentroidController:
    """Move along (goal pressure centre - current pressure centre): a fixed signed step
    length (the paper's) or a signed gain times the error (proportional).

    Args:
        config: the mode, its tuned constants and the limits (see :meth:`CentroidConfig.for_task`).
    """

    def __init__(self, config: CentroidConfig | None = None):
        self.config = config or CentroidConfig()
        self.name = self.config.name
        self._goal_xy: np.ndarray | None = None
        self._background: np.ndarray | None = None

    def reset(self, goal: np.ndarray, background: np.ndarray) -> None:
        """Start a run toward ``goal`` (RGB uint8, any size); ``background`` is a no-contact frame."""
        goal = np.asarray(goal)
        if goal.ndim != 3 or goal.shape[2] != 3 or goal.dtype != np.uint8:
            raise ConfigError(f"the goal must be an RGB uint8 image (H, W, 3), got {goal.dtype} {goal.shape}")
        self._background = to_model_image(np.asarray(background), MODEL_SIZE)
        self._goal_xy = centroid_xy_px(to_model_image(goal, MODEL_SIZE), self._background, self.config.floor_frac)
        if self._goal_xy is None:
            raise ConfigError("the goal image shows no contact (it equals the no-contact background), so "
                              "it has no pressure centre to move toward")

    def step_xy_mm(self, error_px: np.ndarray) -> np.ndarray:
        """(2,) the x/y sensor step for a centroid error (goal - current, px, x right, y up)."""
        cfg = self.config
        dist = float(np.linalg.norm(error_px))
        if dist < cfg.deadband_px:
            return np.zeros(2)
        if cfg.mode == "fixed":
            step = cfg.sign * min(cfg.step_mm, cfg.max_step_mm) * error_px / dist
        else:
            step = cfg.gain_mm_per_px * error_px
            length = float(np.linalg.norm(step))
            if length > cfg.max_step_mm:
                step = step * (cfg.max_step_mm / length)
        return np.asarray(step, dtype=float)

    def act(self, obs: Observation) -> ControlStep:
        """One step toward the goal's pressure centre."""
        if self._goal_xy is None or self._background is None:
            raise ConfigError("CentroidController.act() before reset(goal, background)")
        t0 = time.perf_counter()
        cfg = self.config
        frame = to_model_image(np.asarray(obs.frame), MODEL_SIZE)
        here = centroid_xy_px(frame, self._background, cfg.floor_frac)
        if here is None:  # contact lost: go down to find it again
            return ControlStep(action_mm=np.array([0.0, 0.0, cfg.search_dz_mm]), replan_s=time.perf_counter() - t0,
                               info={"centroid_px": None, "goal_centroid_px": self._goal_xy.tolist()})
        error = self._goal_xy - here  # (2,) px, x right, y up
        step = self.step_xy_mm(error)
        return ControlStep(action_mm=np.array([step[0], step[1], 0.0]), cost=float(np.linalg.norm(error)),
                           replan_s=time.perf_counter() - t0,
                           info={"centroid_px": here.tolist(), "goal_centroid_px": self._goal_xy.tolist()})
