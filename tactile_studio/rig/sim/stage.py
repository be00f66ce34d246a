"""The simulated CNC stage: moves through the world's position servos; on the bench level,
a hobby CNC's backlash and scatter. :mod:`tactile_studio.rig.sim.rig` puts it in a rig."""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from tactile_studio.errors import StageAlarmError
from tactile_studio.rig.base import Limits, jog_feed
from tactile_studio.rig.sim.bench import StageBench
from tactile_studio.rig.sim.world import SimWorld


class SimStage:
    """The simulated CNC stage. Blocking moves; :meth:`stop` halts a move from any thread.

    It is also a :class:`~tactile_studio.rig.base.WatchedStage`: a check can halt a move
    part way (the contact guard watches the load cell during every move), and a
    :class:`~tactile_studio.rig.base.JoggingStage`: one continuous jog at a chosen feed.
    """

    def __init__(self, world: SimWorld, limits: Limits, mechanics: StageBench | None = None):
        self._world = world
        self._limits = limits
        self._stop = threading.Event()
        self._state = "idle"
        self._target_mm = world.carriage_mm()
        # The bench level's lead screws: the carriage lags a reversal by the backlash and
        # ends each move with some scatter; the controller counts steps, so it reports where
        # it sent the carriage (the reading is the carriage plus that error).
        self._mechanics = mechanics
        self._error_mm = np.zeros(3)  # reported minus actual
        self._direction = np.zeros(3)  # the last move's sign per axis
        self._rng = np.random.default_rng(0)

    def reseed(self, rng: np.random.Generator) -> None:
        """The scatter's generator (a rig reset); the screws start taken up in +x, +y, +z."""
        self._rng = rng
        self._direction = np.ones(3)
        self._error_mm = np.zeros(3)
        if self._mechanics is not None:
            self._error_mm = np.full(3, self._mechanics.backlash_mm / 2.0)

    def save_state(self) -> tuple:
        """The stage's own state (the commanded target, the screws' error and direction); with the
        world's, what a twin needs to move as this stage would (its scatter draws are its own)."""
        return self._target_mm.copy(), self._error_mm.copy(), self._direction.copy(), self._state

    def load_state(self, state: tuple) -> None:
        target, error, direction, mode = state
        self._target_mm, self._error_mm, self._direction = target.copy(), error.copy(), direction.copy()
        self._state = mode

    @property
    def position_mm(self) -> np.ndarray:
        """Where the carriage is. The servo sits within ~0.02 mm of its target; the reading
        is clipped to the travel box so that a position read back is always a valid target.
        On the bench level, where the controller believes it is (see :meth:`reseed`)."""
        with self._world.lock:
            return self._limits.clip(self._world.carriage_mm() + self._error_mm)

    @property
    def limits(self) -> Limits:
        return self._limits

    @property
    def state(self) -> str:
        return self._state

    def move_by(self, dx: float, dy: float, dz: float) -> None:
        """Relative move from the last commanded position; refused whole if it would leave the limits."""
        self._move(self._limits.target_for(self._target_mm, (dx, dy, dz)))

    def move_to(self, x: float, y: float, z: float) -> None:
        self._move(self._limits.check((x, y, z)))

    def move_to_watched(self, x: float, y: float, z: float, *, stop_when: Callable[[], bool],
                        every_mm: float) -> bool:
        """Move to (x, y, z) mm, calling ``stop_when()`` at least every ``every_mm`` of travel
        and once more after settling; returns False (the stage holds there, idle) as soon as
        it returns True, True when the move arrived."""
        return self._move(self._limits.check((x, y, z)), until=stop_when, check_mm=every_mm)

    @property
    def max_feed_mm_min(self) -> float:
        return self._world.config.max_feed_mm_min

    def jog_watched(self, x: float, y: float, z: float, *, feed_mm_min: float, stop_when: Callable[[], bool],
                    every_mm: float = float("inf")) -> bool:
        """Jog toward (x, y, z) mm as one move that ramps up, cruises at ``feed_mm_min`` and
        ramps down; ``stop_when()`` runs at least every ``every_mm`` of travel and every 20 ms
        of simulated time, and halts the carriage where it is when it returns True (False
        is returned, the stage idle). True when it arrived."""
        target = self._limits.check((x, y, z))
        feed = jog_feed(feed_mm_min, self.max_feed_mm_min)
        return self._move(target, until=stop_when, check_mm=every_mm, jog_feed_mm_min=feed)

    def _move(self, target_mm: np.ndarray, *, until: Callable[[], bool] | None = None,
              check_mm: float = float("inf"), jog_feed_mm_min: float | None = None) -> bool:
        if self._state == "locked":
            raise StageAlarmError("the stage is stopped; call unlock() before moving it again")
        self._state = "moving"
        self._target_mm = target_mm
        try:
            completed = self._world.move(self._actual_target(target_mm), stop=self._stop, until=until,
                                         check_mm=check_mm, jog_feed_mm_min=jog_feed_mm_min)
        except BaseException:
            self._target_mm = self.position_mm
            self._state = "idle" if not self._stop.is_set() else "locked"
            raise
        if not completed:
            self._target_mm = self.position_mm
            if self._stop.is_set():
                self._state = "locked"
                raise StageAlarmError("the move was stopped; call unlock() before moving again")
        self._state = "idle"
        return completed

    def _actual_target(self, target_mm: np.ndarray) -> np.ndarray:
        """Where the carriage really goes for a commanded ``target_mm`` (the bench's screws)."""
        if self._mechanics is None:
            return target_mm
        step = np.asarray(target_mm, dtype=float) - self.position_mm
        moving = np.abs(step) > 1e-9
        self._direction = np.where(moving, np.sign(step), self._direction)
        half = self._mechanics.backlash_mm / 2.0
        scatter = self._rng.normal(0.0, self._mechanics.repeatability_mm, 3) * moving
        self._error_mm = np.where(moving, self._direction * half - scatter, self._error_mm)
        return np.asarray(target_mm, dtype=float) - self._error_mm

    def stop(self) -> None:
        self._stop.set()
        self._state = "locked"

    def unlock(self) -> None:
        self._stop.clear()
        self._target_mm = self.position_mm
        self._state = "idle"

    def home(self) -> None:
        """Lift to the top of the travel, then go above the object's start position."""
        top = self._limits.z_mm[1]
        here = self._target_mm
        self.move_to(here[0], here[1], top)
        start = self._world.task.start_mm
        self.move_to(start[0], start[1], top)

    def reset_to(self, position_mm) -> None:
        """Place the carriage without motion (rig resets only)."""
        self._world.teleport_carriage(np.asarray(position_mm, dtype=float) - self._error_mm)
        self._target_mm = np.asarray(position_mm, dtype=float)

    def close(self) -> None:
        self.stop()

    def __enter__(self) -> SimStage:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
