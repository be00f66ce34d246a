"""The contact guard: protect the gel by stopping a move once the force (or the image) says stop.

GRBL machines have no load cell, so the guard watches how far the tactile image has moved
away from the no-contact background; where a force is known (the simulator, a rig with a
load cell), it watches that too, on every move, sideways ones included (a die that tips
onto an edge under a sideways drag rises into the gel).

- **Image limit** (every rig): checked before each downward sub-step of at most
  ``substep_mm``; at the limit, the downward move is refused where it stands. Sideways and
  upward moves are never blocked by the image, so the sensor can always be backed off.
- **Force limit** (where a ``force_n()`` source is given): checked during every move that
  is not straight up: on a :class:`~tactile_studio.rig.base.WatchedStage` (the simulator)
  during the motion itself, on any other stage before each sub-step, and once more on
  arrival. Sub-steps are sized from the gel's stiffness, so one sub-step adds at most
  ``force_step_fraction`` of the limit. At the limit the guard stops, then backs off
  straight up until the force is ``release_fraction`` of the limit below it.

:meth:`GuardedStage.move_to` then raises :class:`~tactile_studio.errors.ContactLimitError`;
:meth:`GuardedStage.move_to_holding_depth` (data collection and controller runs) instead
carries on sideways at the relieved height, so an episode goes on. A continuous jog
(:meth:`GuardedStage.jog_watched`, the studio's hold-to-jog and "lower until contact") keeps
the same checks during its one motion on a :class:`~tactile_studio.rig.base.JoggingStage`.

The guard is written against the :class:`~tactile_studio.rig.base.Stage` and
:class:`~tactile_studio.rig.base.TactileSensor` protocols only, so it wraps any stage. Its
settings (:class:`~tactile_studio.rig.guard_config.GuardConfig`) and the image measure
(:func:`~tactile_studio.rig.guard_config.deviation`) are in :mod:`~tactile_studio.rig.guard_config`.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tactile_studio.errors import ContactLimitError
from tactile_studio.rig.base import JoggingStage, Limits, Stage, TactileSensor, WatchedStage, finite_vector
from tactile_studio.rig.guard_config import GuardConfig, deviation

log = logging.getLogger(__name__)

DOWNWARD_TOLERANCE_MM = 0.01  # smaller downward moves pass unguarded (0.03 N at 3.3 N/mm)
RELIEF_EXTRA_MM = 0.05  # each back-off rises this much past the spring's estimate
MAX_RELIEF_MOVES = 20  # back-off moves before the guard gives up (the force does not fall)
MAX_HOLDING_TRIES = 8  # stop-relieve-continue rounds of one move_to_holding_depth
# During a watched move a check is one load-cell reading, so the guard checks this many
# times per sub-step: the force then passes the limit by a fortieth of it, not a quarter.
WATCH_CHECKS_PER_SUBSTEP = 10
FALLBACK_MAX_FEED_MM_MIN = 1000.0  # max_feed_mm_min of a wrapped stage that does not say
# A move held short is logged in full this many times per process, then at each power of ten of
# the process's count: a collection on a yielding die held some 4300 of its 81000 moves short,
# and one line each buried its progress bar.
HELD_SHORT_LOGGED_IN_FULL = 3


class _HeldShortLog:
    """How many moves of this process a guard held short, and the warnings that say so (a few
    in full, then one per power of ten of the count)."""

    def __init__(self):
        self.count = 0
        self._lock = threading.Lock()

    def report(self, target: np.ndarray, here: np.ndarray) -> None:
        with self._lock:
            self.count += 1
            n = self.count
        if n <= HELD_SHORT_LOGGED_IN_FULL:
            log.warning("contact guard: the move to %s kept reaching the limit; holding at %s", target, here)
            if n == HELD_SHORT_LOGGED_IN_FULL:
                log.warning("contact guard: further moves held short are counted, and the count logged at 10, 100, ...")
        elif n == 10 ** round(math.log10(n)):
            log.warning("contact guard: %d moves held short in this process so far (the latest: to %s, held at %s)",
                        n, target, here)


held_short_log = _HeldShortLog()


@dataclass(frozen=True)
class _Stop:
    """Why a guarded move stopped short, and where."""

    reason: str
    by_force: bool


class GuardedStage:
    """A :class:`Stage` that stops a move when the contact limit is reached.

    Args:
        stage: any stage; a :class:`~tactile_studio.rig.base.WatchedStage` is checked during
            its moves, any other in sub-steps.
        sensor: the tactile sensor on it (its background() is the no-contact reference).
        config: limits and sub-step length.
        force_n: optional callable returning the current normal force in newtons; the
            force limit applies only with it (and ``config.max_force_n``).

    Attributes:
        force_stops: how many times the force limit stopped a move (and the guard backed off).
        held_short: how many moves of :meth:`move_to_holding_depth` kept reaching a limit and
            stayed where the last try stopped (:data:`held_short_log` counts the process's).
        last_deviation, last_force_n: the latest readings.
    """

    def __init__(self, stage: Stage, sensor: TactileSensor, config: GuardConfig | None = None,
                 *, force_n: Callable[[], float] | None = None):
        self.stage = stage
        self.sensor = sensor
        self.config = config or GuardConfig()
        self.force_n = force_n
        self._background: np.ndarray | None = None
        self._watched = isinstance(stage, WatchedStage)
        self.last_deviation: float | None = None
        self.last_force_n: float | None = None
        self.force_stops = 0
        self.held_short = 0

    # ----------------------------------------------------------------- checks
    @property
    def watches_force(self) -> bool:
        """Whether the force limit is active (a force source and a limit)."""
        return self.force_n is not None and self.config.max_force_n is not None

    def deviation(self) -> float:
        """The current frame's deviation from the background (see :func:`~tactile_studio.rig.guard_config.deviation`)."""
        if self._background is None:
            self._background = self.sensor.background()
        value = deviation(self.sensor.read(), self._background, percentile=self.config.percentile)
        self.last_deviation = value
        return value

    def reset_background(self) -> None:
        """Forget the cached background (after the sensor captured a new one)."""
        self._background = None

    def _force_stop(self) -> _Stop | None:
        if not self.watches_force:
            return None
        force = float(self.force_n())
        self.last_force_n = force
        if not math.isfinite(force) or force >= self.config.max_force_n:
            return _Stop(f"force {force:.2f} N reached the limit {self.config.max_force_n:g} N", by_force=True)
        return None

    def _image_stop(self) -> _Stop | None:
        dev = self.deviation()
        if dev >= self.config.max_deviation:
            return _Stop(f"image deviation {dev:.1f} reached the limit {self.config.max_deviation:g}", by_force=False)
        return None

    def contact_reason(self) -> str | None:
        """Why pressing further is unsafe now, or None."""
        stop = self._force_stop() or self._image_stop()
        return None if stop is None else stop.reason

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
        """Move to (x, y, z) mm under the guard.

        Raises:
            ContactLimitError: a limit stopped the move. After the force limit the stage
                has backed off straight up; after the image limit it stays where it stopped.
        """
        target = self.limits.check((x, y, z))
        stop = self._guarded_move(target)
        if stop is not None:
            self._raise_stop(stop, target)

    def _raise_stop(self, stop: _Stop, target: np.ndarray) -> None:
        """Back off after the force limit, then raise ContactLimitError saying why and where."""
        relieved = self._relieve() if stop.by_force else None
        pos = self.stage.position_mm
        after = (f"; backed off to z={pos[2]:.3f} mm ({relieved:.2f} N)" if relieved is not None
                 else f"; stopped at z={pos[2]:.3f} mm")
        raise ContactLimitError(
            f"contact guard: {stop.reason} on the way to ({target[0]:.3f}, {target[1]:.3f}, {target[2]:.3f}) mm"
            f"{after}. Move up or sideways, or raise [guard] limits"
        )

    def move_to_holding_depth(self, x: float, y: float, z: float) -> np.ndarray:
        """Move to (x, y, z); where a limit stops the move, carry on sideways at a safe height.

        After the image limit the move goes on at the depth where it stopped; after the
        force limit, at the height the guard backed off to (a hair higher, so that a wobble
        of the read-back position cannot make the retry a press). Returns where the stage
        was finally sent, (3,) mm. Used by data collection and controller runs.
        """
        target = self.limits.check((x, y, z))
        top = self.limits.z_mm[1]
        for _ in range(MAX_HOLDING_TRIES):
            stop = self._guarded_move(target)
            if stop is None:
                return target
            if stop.by_force:
                self._relieve()
            here = np.asarray(self.stage.position_mm, dtype=float)
            target = target.copy()
            target[2] = min(max(here[2], target[2]) + 2 * DOWNWARD_TOLERANCE_MM, top)
        self.held_short += 1
        held_short_log.report(target, here)
        return here

    def move_by(self, dx: float, dy: float, dz: float) -> None:
        """Move by (dx, dy, dz) mm, guarded as :meth:`move_to`."""
        delta = finite_vector((dx, dy, dz), "move")
        target = self.limits.target_for(self.stage.position_mm, delta)
        self.move_to(*target)

    @property
    def max_feed_mm_min(self) -> float:
        """The wrapped stage's fastest jog feed, mm/min."""
        return float(getattr(self.stage, "max_feed_mm_min", FALLBACK_MAX_FEED_MM_MIN))

    def jog_watched(self, x: float, y: float, z: float, *, feed_mm_min: float, stop_when: Callable[[], bool],
                    every_mm: float = math.inf) -> bool:
        """One continuous jog toward (x, y, z) mm under the guard (the studio's hold-to-jog and probing).

        On a :class:`~tactile_studio.rig.base.JoggingStage` the guard's checks join
        ``stop_when()`` (the caller's: a released button, a contact test) during the one
        motion, at the spacing :meth:`move_to` uses; any other stage moves in guarded
        sub-steps with ``stop_when()`` between them. Returns True when it arrived, False
        when ``stop_when()`` ended it.

        Raises:
            ContactLimitError: a limit stopped the jog, as in :meth:`move_to` (after the
                force limit the stage has backed off straight up).
        """
        target = self.limits.check((x, y, z))
        start = np.asarray(self.stage.position_mm, dtype=float)
        delta = target - start
        downward = delta[2] < -DOWNWARD_TOLERANCE_MM
        straight_up = not downward and math.hypot(delta[0], delta[1]) <= DOWNWARD_TOLERANCE_MM
        watch_force = self.watches_force and not straight_up
        # As in a watched move: with a force the image is a second opinion before the motion;
        # without one, the image is watched during the descent.
        watch_image = downward and not self.watches_force
        stop = (self._force_stop() if watch_force else None) or (self._image_stop() if downward else None)
        if stop is not None:
            self._raise_stop(stop, target)  # nothing moved
        if not isinstance(self.stage, JoggingStage):
            return self._stepped_jog(target, start, stop_when)
        step = self.config.substep_mm
        spacing = step / WATCH_CHECKS_PER_SUBSTEP if watch_force else (step if watch_image else math.inf)
        seen: list[_Stop] = []

        def check() -> bool:
            if stop_when():
                return True
            found = (self._force_stop() if watch_force else None) or (self._image_stop() if watch_image else None)
            if found is not None:
                seen.append(found)
            return found is not None

        arrived = self.stage.jog_watched(*target, feed_mm_min=feed_mm_min, stop_when=check,
                                         every_mm=min(every_mm, spacing))
        if not seen and watch_force:
            found = self._force_stop()  # on arrival or release, so a jog never ends above the limit
            if found is not None:
                seen.append(found)
        if seen:
            self._raise_stop(seen[-1], target)
        return arrived

    def _stepped_jog(self, target: np.ndarray, start: np.ndarray, stop_when: Callable[[], bool]) -> bool:
        """A jog on a stage that cannot jog: guarded sub-steps, ``stop_when()`` between them."""
        delta = target - start
        n = max(1, math.ceil(float(np.linalg.norm(delta)) / self.config.substep_mm - 1e-9))
        for i in range(1, n + 1):
            if stop_when():
                return False
            stop = self._guarded_move(start + delta * (i / n))
            if stop is not None:
                self._raise_stop(stop, target)
        return True

    # ----------------------------------------------------------------- the guarded motion
    def _guarded_move(self, target: np.ndarray) -> _Stop | None:
        """Move toward ``target`` with the checks; None when it arrived, else why it stopped."""
        start = np.asarray(self.stage.position_mm, dtype=float)
        delta = target - start
        # A "downward" move of a few microns is a servo or rounding wobble of the read-back
        # position (a stage pushed up by a hard contact reads slightly high), not a press.
        downward = delta[2] < -DOWNWARD_TOLERANCE_MM
        # Straight up (x and y wobbling by as little): a back-off, never blocked.
        straight_up = not downward and math.hypot(delta[0], delta[1]) <= DOWNWARD_TOLERANCE_MM
        if straight_up or not (downward or self.watches_force):
            self.stage.move_to(*target)  # backing off, or sideways without a force source
            return None
        stop = self._force_stop() or (self._image_stop() if downward else None)
        if stop is not None:
            return stop  # nothing moved
        if self._watched:
            return self._watched_move(target, start, downward)
        return self._stepped_move(target, start, downward)

    def _watched_move(self, target: np.ndarray, start: np.ndarray, downward: bool) -> _Stop | None:
        step = self.config.substep_mm
        seen: list[_Stop] = []
        last_image_z = start[2]
        # Where the force is watched during the move, the image was a second opinion
        # before it; without a force, the image is read once per sub-step of descent.
        image_in_move = downward and not self.watches_force

        def stop_when() -> bool:
            nonlocal last_image_z
            stop = self._force_stop()
            if stop is None and image_in_move:
                z = float(self.stage.position_mm[2])
                if z <= last_image_z - step:  # the image once per sub-step of descent
                    last_image_z = z
                    stop = self._image_stop()
            if stop is not None:
                seen.append(stop)
            return stop is not None

        stage: WatchedStage = self.stage  # type: ignore[assignment]
        if stage.move_to_watched(*target, stop_when=stop_when, every_mm=step / WATCH_CHECKS_PER_SUBSTEP):
            return None
        return seen[-1] if seen else _Stop("the stage halted the move", by_force=False)

    def _stepped_move(self, target: np.ndarray, start: np.ndarray, downward: bool) -> _Stop | None:
        delta = target - start
        step = self.config.substep_mm
        # With a force source every part of the path is checked; without, only the descent.
        length = float(np.linalg.norm(delta)) if self.watches_force else float(-delta[2])
        n = max(1, math.ceil(length / step - 1e-9))
        for i in range(1, n + 1):
            if i > 1:
                stop = self._force_stop() or (self._image_stop() if downward else None)
                if stop is not None:
                    return stop
            self.stage.move_to(*(start + delta * (i / n)))
        return self._force_stop()  # on arrival, so a move never ends above the limit

    def _relieve(self) -> float:
        """Back off straight up until the force is under the release level; returns the force, N."""
        cfg = self.config
        release = cfg.release_force_n
        top = self.limits.z_mm[1]
        self.force_stops += 1
        force = float(self.force_n())
        for _ in range(MAX_RELIEF_MOVES):
            if force < release:
                return force
            here = np.asarray(self.stage.position_mm, dtype=float)
            if here[2] >= top:
                break
            if cfg.gel_stiffness_n_per_mm is not None:
                rise = (force - release) / cfg.gel_stiffness_n_per_mm + RELIEF_EXTRA_MM
            else:
                rise = cfg.substep_mm
            self.stage.move_to(here[0], here[1], min(top, here[2] + rise))
            force = float(self.force_n())
            self.last_force_n = force
        if force < release:
            return force
        raise ContactLimitError(
            f"contact guard: backing off did not relieve the gel: {force:.2f} N at z="
            f"{self.stage.position_mm[2]:.3f} mm (limit {cfg.max_force_n:g} N); check what is under the sensor"
        )

    # ----------------------------------------------------------------- pass-through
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
        force = "-" if not self.watches_force else (
            f"{cfg.max_force_n:g} N ({'during moves' if self._watched else 'in sub-steps'})")
        out["contact guard"] = (
            f"max deviation {cfg.max_deviation:g}, max force {force}, sub-step {cfg.substep_mm:.3g} mm"
        )
        return out

    def __enter__(self) -> GuardedStage:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"GuardedStage({self.stage!r})"
