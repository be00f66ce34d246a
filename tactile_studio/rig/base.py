"""The hardware boundary: what a stage, a tactile sensor and a rig are.

Everything is in millimetres, seconds and newtons. Machine coordinates: +z moves the
sensor up, away from the object. Images are RGB ``uint8 (H, W, 3)``.
"""

from __future__ import annotations

import logging
import math
import numbers
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from tactile_studio.errors import ConfigError, StageLimitError

log = logging.getLogger(__name__)

AXES = ("x", "y", "z")
MODEL_SIZE = (48, 64)  # (H, W) of the image the predictive model sees, as in the paper.


@dataclass(frozen=True)
class Limits:
    """The travel box of a stage, in machine coordinates (mm)."""

    x_mm: tuple[float, float]
    y_mm: tuple[float, float]
    z_mm: tuple[float, float]

    def __post_init__(self) -> None:
        for axis in AXES:
            name = f"{axis}_mm"
            pair = getattr(self, name)
            try:
                lo, hi = (float(v) for v in pair)
            except (TypeError, ValueError):
                raise ConfigError(f"Limits.{name} must be two numbers (min, max), got {pair!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ConfigError(f"Limits.{name} must be finite, got {pair!r}")
            if lo >= hi:
                raise ConfigError(f"Limits.{name} is inverted or empty: min {lo} must be below max {hi}")
            object.__setattr__(self, name, (lo, hi))

    @property
    def lower(self) -> np.ndarray:
        """(3,) lower corner, mm."""
        return np.array([self.x_mm[0], self.y_mm[0], self.z_mm[0]])

    @property
    def upper(self) -> np.ndarray:
        """(3,) upper corner, mm."""
        return np.array([self.x_mm[1], self.y_mm[1], self.z_mm[1]])

    def contains(self, point_mm) -> bool:
        """Whether a point lies inside the box (bounds included)."""
        p = np.asarray(point_mm, dtype=float)
        return bool(np.all(np.isfinite(p)) and np.all(p >= self.lower) and np.all(p <= self.upper))

    def clip(self, point_mm) -> np.ndarray:
        """The nearest point inside the box."""
        return np.clip(np.asarray(point_mm, dtype=float), self.lower, self.upper)

    def check(self, target_mm) -> np.ndarray:
        """Return ``target_mm`` as a (3,) array, or raise StageLimitError saying which axis is out."""
        target = finite_vector(target_mm, "target")
        for i, axis in enumerate(AXES):
            lo, hi = getattr(self, f"{axis}_mm")
            if not lo <= target[i] <= hi:
                raise StageLimitError(
                    f"target {axis}={target[i]:.3f} mm is outside the travel limits "
                    f"[{lo:.3f}, {hi:.3f}] mm; nothing moved"
                )
        return target

    def target_for(self, position_mm, delta_mm) -> np.ndarray:
        """The checked target of a relative move from ``position_mm`` by ``delta_mm``."""
        delta = finite_vector(delta_mm, "move")
        return self.check(np.asarray(position_mm, dtype=float) + delta)


def _is_number(value) -> bool:
    """A real number (Python or NumPy, 0-d arrays included), but not a bool or a string."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return value.dtype.kind in "iuf"
    return isinstance(value, (numbers.Real, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def finite_vector(values, what: str) -> np.ndarray:
    """Three finite numbers as a float array, or StageLimitError naming the bad component.

    Python and NumPy ints and floats are numbers; bools and strings are not (``"1"`` or
    ``True`` as a move distance is a caller's bug, refused rather than read as 1 mm).
    """
    expected = f"{what} must be three numbers (x, y, z) in mm"
    if isinstance(values, (str, bytes)):
        raise StageLimitError(f"{expected}, got the string {values!r}; nothing moved")
    if isinstance(values, np.ndarray):
        if values.dtype.kind not in "iuf":
            raise StageLimitError(f"{expected}, got an array of {values.dtype} {values!r}; nothing moved")
        items = list(values.reshape(-1))
    else:
        try:
            items = list(values)
        except TypeError:
            raise StageLimitError(f"{expected}, got {values!r} ({type(values).__name__}); nothing moved") from None
    if len(items) != 3:
        raise StageLimitError(f"{expected}, got {len(items)} values: {values!r}; nothing moved")
    for i, axis in enumerate(AXES):
        if not _is_number(items[i]):
            raise StageLimitError(
                f"{what} {axis} is {items[i]!r} ({type(items[i]).__name__}): {expected} "
                "(int or float, not bool or str); nothing moved"
            )
    vec = np.array([float(v) for v in items])
    for i, axis in enumerate(AXES):
        if not math.isfinite(vec[i]):
            raise StageLimitError(f"{what} {axis} is {vec[i]}: moves must be finite numbers in mm; nothing moved")
    return vec


@runtime_checkable
class Stage(Protocol):
    """A 3-axis positioning stage carrying the tactile sensor face-down."""

    @property
    def position_mm(self) -> np.ndarray:
        """(3,) current position in machine coordinates, mm."""
        ...

    @property
    def limits(self) -> Limits:
        """The configured travel box; no target outside it is ever commanded."""
        ...

    @property
    def state(self) -> str:
        """One of ``idle``, ``moving``, ``locked`` (after a stop or alarm) or ``fault``."""
        ...

    def move_by(self, dx: float, dy: float, dz: float) -> None:
        """Move relative to the current position and block until the motion is done."""
        ...

    def move_to(self, x: float, y: float, z: float) -> None:
        """Move to an absolute position and block until the motion is done."""
        ...

    def stop(self) -> None:
        """Emergency stop: halt now, and refuse moves until :meth:`unlock`."""
        ...

    def unlock(self) -> None:
        """Clear a stop or alarm so that moves are accepted again."""
        ...

    def home(self) -> None:
        """Run the machine's homing cycle, where it has one."""
        ...

    def close(self) -> None:
        """Release the device."""
        ...


@runtime_checkable
class WatchedStage(Protocol):
    """A stage that can run a check during a move and halt there (optional, beside :class:`Stage`).

    The simulated stage is one; the contact guard uses it to watch the force during
    every move instead of splitting moves into checked sub-steps.
    """

    def move_to_watched(self, x: float, y: float, z: float, *, stop_when: Callable[[], bool],
                        every_mm: float) -> bool:
        """Move to (x, y, z) mm, calling ``stop_when()`` at least every ``every_mm`` of
        travel and once more on arrival; when it returns True, halt where the stage is
        (idle, not locked) and return False. Returns True when the move arrived."""
        ...


@runtime_checkable
class JoggingStage(Protocol):
    """A stage that runs a continuous jog as one cancellable motion (optional, beside :class:`Stage`).

    For the studio's hold-to-jog and "lower until contact": one motion toward a target at a
    chosen feed, ended early by a check, never a train of short moves. GRBL: one ``$J=``
    line, then the jog-cancel byte 0x85; the simulator: one trapezoidal move halted where
    the carriage is.
    """

    @property
    def max_feed_mm_min(self) -> float:
        """The fastest feed a jog may ask for, mm/min (faster requests are capped to it)."""
        ...

    def jog_watched(self, x: float, y: float, z: float, *, feed_mm_min: float, stop_when: Callable[[], bool],
                    every_mm: float = math.inf) -> bool:
        """Jog toward (x, y, z) mm at ``feed_mm_min`` (capped to :attr:`max_feed_mm_min`),
        calling ``stop_when()`` often (at least every ``every_mm`` of travel, where the stage
        can check by distance, else every few tens of milliseconds at a feed low enough for
        that spacing). When it returns True the jog is cancelled (the stage decelerates and
        stays idle, not locked) and False is returned; True when it arrived. :meth:`Stage.stop`
        from another thread halts it, locks the stage and raises StageAlarmError."""
        ...


def jog_feed(feed_mm_min, max_feed_mm_min: float) -> float:
    """A jog's feed, mm/min: a positive finite number, capped to ``max_feed_mm_min``."""
    if not _is_number(feed_mm_min) or not (math.isfinite(float(feed_mm_min)) and float(feed_mm_min) > 0):
        raise StageLimitError(f"a jog feed must be a positive number of mm/min, got {feed_mm_min!r}; nothing moved")
    return min(float(feed_mm_min), float(max_feed_mm_min))


def lift(stage: Stage, z_mm: float | None = None, *, clearance_mm: float = 1.0) -> np.ndarray:
    """Move straight up, off the object: to ``z_mm`` (default: the top of the travel), and
    at least ``clearance_mm`` above where the stage is now, within the travel box.

    Never a downward move, even when the object has pushed the sensor above ``z_mm`` (a
    die tipping onto an edge does). Returns the target, (3,) mm.
    """
    here = np.asarray(stage.position_mm, dtype=float)
    top = stage.limits.z_mm[1]
    z = top if z_mm is None else float(z_mm)
    target = np.array([here[0], here[1], min(top, max(z, here[2] + clearance_mm))])
    if target[2] > here[2]:
        stage.move_to(*target)
    return target


def lift_after_failure(stage: Stage, z_mm: float | None = None) -> np.ndarray | None:
    """:func:`lift`, after a run, a job or a collection failed or was cancelled: never after a STOP
    or an alarm (a ``locked`` stage stays where it stopped) nor on a lost one (``fault``), and never
    raising (a lost port must not hide the failure being reported). Returns where the stage ended,
    None where it did not move (the reason is logged)."""
    try:
        if stage.state in ("locked", "fault"):
            log.warning("the sensor was not lifted: the stage is %s", stage.state)
            return None
        lift(stage, z_mm)
        return np.asarray(stage.position_mm, dtype=float)
    except Exception as exc:
        log.warning("could not lift the sensor: %s", exc)
        return None


@runtime_checkable
class TactileSensor(Protocol):
    """A GelSight-style sensor: a camera looking at an elastomer gel."""

    @property
    def native_size(self) -> tuple[int, int]:
        """(H, W) of :meth:`read`'s frames."""
        ...

    def read(self) -> np.ndarray:
        """The newest frame, RGB ``uint8 (H, W, 3)`` at the native size."""
        ...

    def background(self) -> np.ndarray:
        """A no-contact frame, RGB ``uint8 (H, W, 3)`` at the native size."""
        ...

    def close(self) -> None:
        """Release the device."""
        ...


@dataclass(frozen=True)
class GroundTruth:
    """What a simulated rig knows and a real one does not. For evaluation only.

    Controllers never read this; it scores them.
    """

    object_pos_mm: np.ndarray  # (3,) object frame origin in world coordinates
    object_quat: np.ndarray  # (4,) w, x, y, z
    force_n: float  # total normal force on the gel (the simulated load cell)
    contact_area_mm2: float  # area of the gel that is indented
    contact_centroid_mm: np.ndarray | None  # (2,) pressure centroid on the gel, sensor frame
    max_indent_mm: float
    die_top_face: int | None = None  # numeral (1-20) on top, die task only
    stick_deflection_deg: np.ndarray | None = None  # (2,) about x and y, stick task only
    extra: dict = field(default_factory=dict)


class Rig:
    """A stage and a sensor, opened together and closed together.

    Use :func:`tactile_studio.rig.open_rig` to make one.
    """

    def __init__(self, stage: Stage, sensor: TactileSensor, *, spec: str, task: str | None = None,
                 start_mm=None, reset_config=None):
        self.stage = stage
        self.sensor = sensor
        self.spec = spec
        self.task = task  # "ball", "stick", "die" where known
        # A safe pose just above the object, where collection and runs begin (None: unknown).
        self.start_mm = None if start_mm is None else finite_vector(start_mm, "start pose")
        # rig.toml's [reset] (a rig.config.ResetConfig): how collection brings the object back on
        # hardware; None: the default, and always on simulated rigs. Not ``reset``: that is the method.
        self.reset_config = reset_config
        self.warnings: list[str] = []  # what a person must know before moving it (the studio shows them)

    @property
    def is_simulated(self) -> bool:
        return False

    @property
    def moves_take_time(self) -> bool:
        """Whether a move takes the stage's wall-clock time (hardware; a simulator in real time):
        then a run plans the next step while the stage moves (``run_episode(pipelined=...)``)."""
        return True

    def force_n(self) -> float | None:
        """The load cell's total normal force, N, where the rig has one (else None)."""
        return None

    @property
    def gel_stiffness_n_per_mm(self) -> float | None:
        """The gel's spring rate, N/mm, where known (the simulator); the contact guard
        sizes its sub-steps from it. None: unknown."""
        return None

    def clock_s(self) -> float:
        """Seconds on the rig's clock: wall time on hardware, simulated time in the simulator."""
        return time.monotonic()

    def ground_truth(self) -> GroundTruth | None:
        """Simulator ground truth; ``None`` on real hardware."""
        return None

    def reset(self, seed: int | np.random.Generator | None = None) -> None:
        """Bring the task back to its start state (the simulator's reset; on hardware collection
        uses the hook that :func:`tactile_studio.data.resets.reset_for` builds from ``reset_config``)."""
        raise NotImplementedError(f"rig {self.spec!r} has no automatic reset")

    def close(self) -> None:
        self.stage.close()
        self.sensor.close()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Rig({self.spec!r})"
