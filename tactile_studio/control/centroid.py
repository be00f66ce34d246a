"""The paper's hand-designed baseline: move along the vector between pressure centres.

Pressure centre = the centroid of the squared difference to a blank (no-contact) frame
(:func:`tactile_studio.rig.images.pressure_centroid_px`), computed on the 48x64 model
image for the goal and for the current frame alike. Each step the sensor moves by::

    action_xy_mm = gain_mm_per_px * (goal_centroid - current_centroid)   (x right, y up)

clipped to ``max_step_mm`` in length, with z held (the runner's depth band keeps the
contact). The image axes follow the sensor convention of docs/architecture.md: columns
grow with +x, rows with -y.

How the contact moves in the image when the sensor moves differs per task, so the gain is
a signed per-task constant: a ball rolling under the gel moves half as far as the sensor
in the world, i.e. its contact moves *opposite* to the sensor in the image at half the
sensor's speed (gain about -1 mm per model pixel of 0.5 mm); the stick cap is dragged
along with the sensor and slips, so its contact also moves opposite but faster. The
constants in :data:`TASK_GAINS` were chosen by a grid search over the gain on held-out
goals (``tactile-studio bench --tune-centroid``; see docs/control.md for the numbers).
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

# Signed sensor displacement (mm) per model pixel of centroid error; from the tuning grid
# on held-out goals (docs/control.md). Negative: the contact moves opposite to the sensor.
TASK_GAINS = {"ball": -1.0, "stick": -0.5, "die": -0.25}
GAIN_GRID = (-2.0, -1.5, -1.0, -0.75, -0.5, -0.25, 0.25, 0.5, 1.0)  # what --tune-centroid tries


@dataclass(frozen=True)
class CentroidConfig:
    """The baseline's settings."""

    gain_mm_per_px: float = -1.0  # signed step length per pixel of error (see TASK_GAINS)
    max_step_mm: float = 6.0  # longest x/y step, the data's action bound
    deadband_px: float = 0.25  # closer than this to the goal centroid: stay
    floor_frac: float = 0.1  # energy below this fraction of the peak is ignored (sensor noise)
    search_dz_mm: float = -0.2  # no contact visible: move down this much to find it again

    def __post_init__(self) -> None:
        for name in ("gain_mm_per_px", "max_step_mm", "deadband_px", "floor_frac", "search_dz_mm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"CentroidConfig.{name} must be a finite number, got {v!r}")
        if self.max_step_mm <= 0:
            raise ConfigError(f"CentroidConfig.max_step_mm must be positive, got {self.max_step_mm!r}")
        if not 0 <= self.floor_frac < 1:
            raise ConfigError(f"CentroidConfig.floor_frac must be in [0, 1), got {self.floor_frac!r}")

    @classmethod
    def for_task(cls, task: str | None, **overrides) -> CentroidConfig:
        """The tuned config of a task (ball, stick, die); unknown tasks get the ball's."""
        return cls(gain_mm_per_px=TASK_GAINS.get(task or "", TASK_GAINS["ball"]), **overrides)


def centroid_xy_px(frame: np.ndarray, background: np.ndarray, floor_frac: float) -> np.ndarray | None:
    """(2,) the pressure centre in model pixels as (x right, y up) from the image centre, or None."""
    c = pressure_centroid_px(frame, background, floor_frac=floor_frac)  # (col, row)
    if c is None:
        return None
    h, w = frame.shape[:2]
    return np.array([c[0] - (w - 1) / 2, (h - 1) / 2 - c[1]])


class CentroidController:
    """Move along (goal pressure centre - current pressure centre), scaled by a signed gain.

    Args:
        config: the gain and limits (see :meth:`CentroidConfig.for_task`).
    """

    name = "centroid"

    def __init__(self, config: CentroidConfig | None = None):
        self.config = config or CentroidConfig()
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
        dist = float(np.linalg.norm(error))
        step = np.zeros(2) if dist < cfg.deadband_px else cfg.gain_mm_per_px * error
        length = float(np.linalg.norm(step))
        if length > cfg.max_step_mm:
            step *= cfg.max_step_mm / length
        return ControlStep(action_mm=np.array([step[0], step[1], 0.0]), cost=dist, replan_s=time.perf_counter() - t0,
                           info={"centroid_px": here.tolist(), "goal_centroid_px": self._goal_xy.tolist()})
