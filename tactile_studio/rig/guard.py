"""The contact guard: protect the gel by refusing to press on once the image (or force) says stop.

GRBL machines have no load cell, so the guard watches how far the tactile image has moved
away from the no-contact background; where a force is known (the simulator), it watches
that too. Downward moves run in small sub-steps with a check before each one; lateral and
upward moves are never blocked, so the sensor can always be backed off.

The guard is written against the :class:`~tactile_studio.rig.base.Stage` and
:class:`~tactile_studio.rig.base.TactileSensor` protocols only, so it wraps any stage.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tactile_studio.errors import ConfigError, ContactLimitError
from tactile_studio.rig.base import Limits, Stage, TactileSensor, finite_vector
from tactile_studio.rig.images import to_model_image

log = logging.getLogger(__name__)

DOWNWARD_TOLERANCE_MM = 0.01  # smaller downward moves pass unguarded (0.03 N at 3.3 N/mm)


@dataclass(frozen=True)
class GuardConfig:
    """When to stop pressing."""

    max_deviation: float = 60.0  # intensity levels (0-255): the guard's image measure, see deviation()
    max_force_n: float | None = None  # newtons; used only where a force_n() source is given
    step_mm: float = 0.25  # the longest downward sub-step between two checks
    percentile: float = 99.0  # deviation is this percentile of the per-pixel change

    def __post_init__(self) -> None:
        for name in ("max_deviation", "step_mm"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0 < value < math.inf):
                raise ConfigError(f"GuardConfig.{name} must be a positive number, got {value!r}")
        f = self.max_force_n
        if f is not None and (isinstance(f, bool) or not isinstance(f, (int, float)) or not (0 < f < math.inf)):
            raise ConfigError(f"GuardConfig.max_force_n must be a positive number of newtons or None, got {f!r}")
        p = self.percentile
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not (0 < p <= 100):
            raise ConfigError(f"GuardConfig.percentile must be in (0, 100], got {p!r}")


def deviation(frame: np.ndarray, background: np.ndarray, *, percentile: float = 99.0) -> float:
    """How far a frame is from the background, in intensity levels (0-255).

    Both RGB ``uint8 (H, W, 3)`` images are area-downsampled to the model size (which
    averages out sensor noise), the per-pixel change is the largest channel's absolute
    difference, and the result is its ``percentile`` (so a small, deep dent counts).
    """
    if frame.shape != background.shape:
        raise ValueError(f"frame {frame.shape} and background {background.shape} differ in shape")
    a = to_model_image(frame).astype(np.float32)  # (48, 64, 3)
    b = to_model_image(background).astype(np.float32)
    change = np.abs(a - b).max(axis=2)  # (48, 64)
    return float(np.percentile(change, percentile))


class GuardedStage:
    """A :class:`Stage` that stops pressing down when the contact limit is reached.

    Args:
        stage: any stage.
        sensor: the tactile sensor on it (its background() is the no-contact reference).
        config: limits and sub-step length.
        force_n: optional callable returning the current normal force in newtons.
    """

    def __init__(self, stage: Stage, sensor: TactileSensor, config: GuardConfig | None = None,
                 *, force_n: Callable[[], float] | None = None):
        self.stage = stage
        self.sensor = sensor
        self.config = config or GuardConfig()
        self.force_n = force_n
        self._background: np.ndarray | None = None
        self.last_deviation: float | None = None
        self.last_force_n: float | None = None

    # ----------------------------------------------------------------- checks
    def deviation(self) -> float:
        """The current frame's deviation from the background (see :func:`deviation`)."""
        if self._background is None:
            self._background = self.sensor.background()
        value = deviation(self.sensor.read(), self._background, percentile=self.config.percentile)
        self.last_deviation = value
        return value

    def reset_background(self) -> None:
        """Forget the cached background (after the sensor captured a new one)."""
        self._background = None

    def contact_reason(self) -> str | None:
        """Why pressing further is unsafe now, or None."""
        cfg = self.config
        if self.force_n is not None and cfg.max_force_n is not None:
            force = float(self.force_n())
            self.last_force_n = force
            if not math.isfinite(force) or force >= cfg.max_force_n:
                return f"force {force:.2f} N reached the limit {cfg.max_force_n:g} N"
        dev = self.deviation()
        if dev >= cfg.max_deviation:
            return f"image deviation {dev:.1f} reached the limit {cfg.max_deviation:g}"
        return None

    # ----------------------------------------------------------------- Stage protocol
    @property
    def position_mm(self) -> np.ndarray:
        return self.stage.position_mm

    @property
    def limits(self) -> Limits:
        return self.stage.limits

    @property
    def state(self) -> str:
        return self.stage.state

    def move_to(self, x: float, y: float, z: float) -> None:
        """Move to (x, y, z) mm; downward parts in checked sub-steps (ContactLimitError on contact)."""
        target = self.limits.check((x, y, z))
        start = np.asarray(self.stage.position_mm, dtype=float)
        dz = target[2] - start[2]
        # A "downward" move of a few microns is a servo or rounding wobble of the read-back
        # position (a stage pushed up by a hard contact reads slightly high), not a press.
        if dz >= -DOWNWARD_TOLERANCE_MM:
            self.stage.move_to(*target)
            return
        n = max(1, math.ceil(-dz / self.config.step_mm - 1e-9))
        for i in range(1, n + 1):
            reason = self.contact_reason()
            if reason is not None:
                pos = self.stage.position_mm
                raise ContactLimitError(
                    f"contact guard: {reason}; refused to move further down from z={pos[2]:.3f} mm "
                    f"(target z={target[2]:.3f} mm). Move up or sideways, or raise [guard] limits"
                )
            self.stage.move_to(*(start + (target - start) * (i / n)))

    def move_to_holding_depth(self, x: float, y: float, z: float) -> np.ndarray:
        """Move to (x, y, z); if the guard refuses the downward part, move only sideways.

        The sideways move holds the depth where the guard stopped (a hair higher, so that a
        wobble of the read-back position cannot make the retry a press). Returns the target
        that was finally commanded, (3,) mm. Used by data collection and controller runs.
        """
        target = self.limits.check((x, y, z))
        try:
            self.move_to(*target)
            return target
        except ContactLimitError:
            here = np.asarray(self.stage.position_mm, dtype=float)
            target[2] = min(max(here[2], target[2]) + 2 * DOWNWARD_TOLERANCE_MM, self.limits.z_mm[1])
            self.move_to(*target)
            return target

    def move_by(self, dx: float, dy: float, dz: float) -> None:
        """Move by (dx, dy, dz) mm, guarded as :meth:`move_to`."""
        delta = finite_vector((dx, dy, dz), "move")
        target = self.limits.target_for(self.stage.position_mm, delta)
        self.move_to(*target)

    def stop(self) -> None:
        self.stage.stop()

    def unlock(self) -> None:
        self.stage.unlock()

    def home(self) -> None:
        self.stage.home()

    def close(self) -> None:
        self.stage.close()

    def info(self) -> dict[str, str]:
        """The wrapped stage's info (where it has any) and the guard's settings."""
        inner = getattr(self.stage, "info", None)
        out = dict(inner()) if callable(inner) else {}
        cfg = self.config
        out["contact guard"] = (
            f"max deviation {cfg.max_deviation:g}, max force "
            f"{'-' if cfg.max_force_n is None or self.force_n is None else f'{cfg.max_force_n:g} N'}, "
            f"sub-step {cfg.step_mm:g} mm"
        )
        return out

    def __enter__(self) -> GuardedStage:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"GuardedStage({self.stage!r})"
