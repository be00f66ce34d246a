"""The contact guard's settings and its image measure: :class:`GuardConfig` and :func:`deviation`.

:class:`GuardConfig` says when to stop pressing (an image deviation, a force) and how finely
to check (the sub-step, from the gel's stiffness where it is known); :func:`deviation` is how
far a tactile frame has moved from the no-contact background. The guard that applies them to
a stage's moves, :class:`~tactile_studio.rig.guard.GuardedStage`, is in
:mod:`~tactile_studio.rig.guard`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tactile_studio.errors import ConfigError
from tactile_studio.rig.images import to_model_image

DEFAULT_STEP_MM = 0.25  # the sub-step where the gel's stiffness is unknown (0.8 N at 3.3 N/mm)


def _positive(name: str, value, *, upper: float = math.inf, none_ok: bool = False) -> None:
    if value is None and none_ok:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0 < value < upper):
        bound = "a positive number" if upper == math.inf else f"in (0, {upper:g})"
        raise ConfigError(f"GuardConfig.{name} must be {bound}{' or None' if none_ok else ''}, got {value!r}")


DEFAULT_MAX_FORCE_N = 6.0  # the protocols' force limit (CollectConfig, RunConfig), where a force is known
DEFAULT_MAX_DEVIATION = 120.0  # their image limit (levels)


@dataclass(frozen=True)
class GuardConfig:
    """When to stop pressing, and how finely to check."""

    max_deviation: float = 60.0  # intensity levels (0-255): the guard's image measure, see deviation()
    max_force_n: float | None = None  # newtons; used only where a force_n() source is given
    # The longest sub-step (mm) between two checks. None: derived from the gel's stiffness
    # where it and the force limit are known, else DEFAULT_STEP_MM. Given and derivable:
    # the smaller of the two.
    step_mm: float | None = None
    gel_stiffness_n_per_mm: float | None = None  # the gel's spring rate, N/mm, where known
    force_step_fraction: float = 0.25  # one sub-step adds at most this fraction of max_force_n
    release_fraction: float = 0.25  # after the force limit, back off until this fraction below it
    percentile: float = 99.0  # deviation is this percentile of the per-pixel change

    def __post_init__(self) -> None:
        _positive("max_deviation", self.max_deviation)
        for name in ("max_force_n", "step_mm", "gel_stiffness_n_per_mm"):
            _positive(name, getattr(self, name), none_ok=True)
        _positive("force_step_fraction", self.force_step_fraction, upper=1.0)
        _positive("release_fraction", self.release_fraction, upper=1.0)
        p = self.percentile
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not (0 < p <= 100):
            raise ConfigError(f"GuardConfig.percentile must be in (0, 100], got {p!r}")

    @property
    def force_step_mm(self) -> float | None:
        """The travel that adds ``force_step_fraction`` of the force limit, mm (None: unknown)."""
        if self.max_force_n is None or self.gel_stiffness_n_per_mm is None:
            return None
        return self.force_step_fraction * self.max_force_n / self.gel_stiffness_n_per_mm

    @property
    def substep_mm(self) -> float:
        """The longest travel between two checks, mm (see ``step_mm``)."""
        steps = [s for s in (self.step_mm, self.force_step_mm) if s is not None]
        return min(steps) if steps else DEFAULT_STEP_MM

    @property
    def release_force_n(self) -> float | None:
        """The force a back-off goes below, N."""
        return None if self.max_force_n is None else self.max_force_n * (1.0 - self.release_fraction)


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


def default_guard(*, measures_force: bool) -> GuardConfig:
    """The guard of a rig.toml without a ``[guard]`` table. Where a force is known (a simulated
    part) the protocols' own limits (6 N, image 120), so the rig's guard never refuses what
    collection and runs are built to do; on a camera alone the image limit 60 that
    docs/real-rig.md says to calibrate."""
    if measures_force:
        return GuardConfig(max_deviation=DEFAULT_MAX_DEVIATION, max_force_n=DEFAULT_MAX_FORCE_N)
    return GuardConfig()
