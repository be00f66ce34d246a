"""The studio's motion worker and hardware lock: GUI callbacks post stage commands, one thread runs them.

:class:`HardwareLock` lets one driver (``"jog"``, or a job's name) move the stage at a time;
:class:`Jog` is one continuous jog (press to release, with a deadman) or "lower until
contact" probe. :class:`MotionWorker` is a mixin of
:class:`~tactile_studio.studio.state.StudioState`: its ``post_*`` methods queue a command
and return; its worker thread (``_motion_loop``, started by the state) takes the hardware
lock for each one and runs it through the contact guard. It uses the state's rig, lent and
fault bookkeeping (``_rig``, ``_lent``, ``_reconnect``, ``why_no_rig``), its notifications
and the queue and jog slots the state creates (``_moves``, ``_jog``, ``_jog_lock``,
``_manual_guard``, ``_closed``). The rest of the shared state is in
:mod:`~tactile_studio.studio.state`.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Iterator

import numpy as np

from tactile_studio.errors import DeviceNotConnectedError, StageInterruptedError, TactileStudioError
from tactile_studio.rig import Rig
from tactile_studio.rig.base import AXES, finite_vector
from tactile_studio.rig.contact import contact_test, guarded_stage, lower_until_contact
from tactile_studio.rig.guard import GuardedStage

log = logging.getLogger(__name__)


def driver_of(stage):
    """The driver under any wrappers (the contact guard keeps the stage it guards as ``.stage``)."""
    while hasattr(stage, "stage"):
        stage = stage.stage
    return stage

JOG_OWNER = "jog"
MOVES = ("move_by", "move_to", "jog", "lower")  # refused while the stage is locked
MAX_PENDING_MOVES = 3  # clicks beyond this while the stage is busy are dropped, not queued up
# A continuous jog stops by itself when no "still held" message came for this long: a lost
# release (a closed tab, a dropped message, a stalled connection) never leaves the stage running.
JOG_DEADMAN_S = 0.5


def outside_box(limits, target_mm) -> str:
    """Which coordinates of ``target_mm`` lie outside ``limits``, in words ("" when it is inside):
    ``x 50 is above the box's 14; y -50 is below its -14 (box x -14..14, y -14..14, z 4.5..30 mm)``."""
    out = []
    for i, axis in enumerate(AXES):
        lo, hi = getattr(limits, f"{axis}_mm")
        if target_mm[i] > hi:
            out.append(f"{axis} {target_mm[i]:g} is above the box's {hi:g}")
        elif target_mm[i] < lo:
            out.append(f"{axis} {target_mm[i]:g} is below the box's {lo:g}")
    if not out:
        return ""
    box = ", ".join(f"{a} {getattr(limits, f'{a}_mm')[0]:g}..{getattr(limits, f'{a}_mm')[1]:g}" for a in AXES)
    return f"{'; '.join(out)} (box {box} mm)"


class HardwareBusyError(TactileStudioError, RuntimeError):
    """Someone else (a job, or the jog panel) is driving the stage right now."""


class HardwareLock:
    """One owner of the stage at a time: ``"jog"`` for manual motion, or a job's name.

    A plain lock would do for mutual exclusion; the owner's name is what lets a refused
    click say *who* has the machine.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._owner: str | None = None

    @property
    def owner(self) -> str | None:
        return self._owner

    def acquire(self, owner: str, timeout_s: float = 0.0) -> bool:
        ok = self._lock.acquire(timeout=timeout_s) if timeout_s > 0 else self._lock.acquire(blocking=False)
        if ok:
            self._owner = owner
        return ok

    def release(self, owner: str) -> None:
        if self._owner != owner:
            raise RuntimeError(f"{owner!r} released the hardware lock held by {self._owner!r}")
        self._owner = None
        self._lock.release()

    @contextlib.contextmanager
    def hold(self, owner: str, timeout_s: float = 0.0) -> Iterator[None]:
        """Hold the lock for a block, or raise HardwareBusyError naming the current owner."""
        if not self.acquire(owner, timeout_s):
            raise HardwareBusyError(f"the stage is in use by {self._owner or 'another driver'}; wait or press STOP")
        try:
            yield
        finally:
            self.release(owner)


class Jog:
    """One continuous jog, press to release, along one axis toward the travel box's edge.

    The GUI keeps it alive (:meth:`keep_alive`, on every "still held" message) and ends it
    (:meth:`release`); the motion worker runs it as one jog of the stage and stops it at
    the release, or by itself when the keep-alives stop for ``deadman_s`` (a deadman).
    Thread-safe: GUI threads call keep_alive/release while the worker polls :meth:`should_stop`.

    Args:
        axis: 0, 1, 2 for x, y, z.
        direction: +1 or -1 (+z is up, away from the object).
        feed_mm_min: the jog's feed (capped to the stage's max feed).
        deadman_s: stop when no keep-alive came for this long (inf: only a release stops it).
        contact: for "lower until contact", the contact test's (force N, image deviation levels).
    """

    def __init__(self, axis: int, direction: int, feed_mm_min: float, *, deadman_s: float = JOG_DEADMAN_S,
                 contact: tuple[float, float] | None = None):
        if axis not in (0, 1, 2) or direction not in (-1, 1):
            raise ValueError(f"a jog needs axis 0-2 and direction +-1, got {axis!r}, {direction!r}")
        self.axis, self.direction, self.feed_mm_min, self.deadman_s = axis, direction, float(feed_mm_min), deadman_s
        self.contact = contact
        self._alive_s = time.monotonic()
        self._released = threading.Event()
        self.deadman_fired = False
        self.ended = threading.Event()  # the worker is done with it (it ran, or was skipped)

    def keep_alive(self) -> None:
        self._alive_s = time.monotonic()

    def release(self) -> None:
        self._released.set()

    @property
    def released(self) -> bool:
        return self._released.is_set()

    def should_stop(self) -> bool:
        """Released, or the deadman ran out (the motion's stop test, called every few ms)."""
        if self._released.is_set():
            return True
        if time.monotonic() - self._alive_s > self.deadman_s:
            self.deadman_fired = True
            return True
        return False

    def __repr__(self) -> str:
        return f"Jog({'+' if self.direction > 0 else '-'}{AXES[self.axis]}, {self.feed_mm_min:g} mm/min)"


class MotionWorker:
    """Stage commands off the GUI threads: posted by callbacks, run one at a time under the hardware lock."""

    def post_move_by(self, delta_mm) -> None:
        self._post("move_by", tuple(float(v) for v in delta_mm))

    def post_move_to(self, target_mm) -> None:
        self._post("move_to", tuple(float(v) for v in target_mm))

    def post_home(self) -> None:
        self._post("home", ())

    def post_jog(self, axis: int, direction: int, feed_mm_min: float) -> Jog:
        """Start a continuous jog toward the edge of the travel box; returns it, to keep alive and release.

        A jog already running (or a probe) is released first: one continuous motion at a time.
        """
        return self._post_jog(Jog(axis, direction, feed_mm_min))

    def post_lower_until_contact(self, *, force_n: float, deviation_levels: float, feed_mm_min: float) -> Jog:
        """Probe: lower the sensor slowly until the contact test says touching (the load cell
        reads ``force_n``, or without one the image deviates ``deviation_levels``), then stop.
        Through the contact guard; STOP, or the next jog, ends it. Returns its handle."""
        probe = Jog(2, -1, feed_mm_min, deadman_s=float("inf"), contact=(float(force_n), float(deviation_levels)))
        return self._post_jog(probe, kind="lower")

    def _post_jog(self, jog: Jog, kind: str = "jog") -> Jog:
        with self._jog_lock:
            if self._jog is not None:
                self._jog.release()
            self._jog = jog
        self._moves.put((kind, (jog,)))  # never dropped: a release must find it, and it ends by itself
        return jog

    def post_unlock(self) -> None:
        self._post("unlock", ())

    def _post(self, kind: str, args: tuple) -> None:
        if self._moves.qsize() >= MAX_PENDING_MOVES and kind in ("move_by", "move_to"):
            return
        self._moves.put((kind, args))

    def cancel_pending_moves(self) -> None:
        """Drop queued stage commands (the one running finishes)."""
        with contextlib.suppress(queue.Empty):
            while True:
                kind, args = self._moves.get_nowait()
                if kind in ("jog", "lower"):
                    args[0].release()
                    args[0].ended.set()
                self._moves.task_done()

    def motion_idle(self) -> bool:
        """No stage command queued or running (tests wait on this)."""
        return self._moves.unfinished_tasks == 0

    def _motion_loop(self) -> None:
        while not self._closed.is_set():
            try:
                kind, args = self._moves.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._run_motion(kind, args)
            finally:
                self._moves.task_done()

    def _run_motion(self, kind: str, args: tuple) -> None:
        try:
            with self.hardware.hold(JOG_OWNER, timeout_s=0.5):
                rig = self._rig
                if rig is None and kind == "unlock" and not self._lent:
                    self._reconnect(None)  # fault: Unlock reopens the rig, every time it is pressed
                    return
                if rig is None:
                    if self._lent:
                        raise HardwareBusyError(self.why_no_rig())
                    raise DeviceNotConnectedError(self.why_no_rig())
                stage = rig.stage
                if kind in MOVES and stage.state == "locked":
                    # Said before any travel-box check: a locked stage at the edge is locked, not at a limit.
                    reason = getattr(driver_of(stage), "lock_reason", None) or self._stop_reason or "it was stopped"
                    self.notify("Locked", f"the stage is locked ({reason}); press Unlock to move again", "warning")
                    return
                self._activity = kind
                if kind == "move_by":
                    here = np.asarray(stage.position_mm, dtype=float)
                    self._clamped_move(rig, here + finite_vector(args, "move"), "step")
                elif kind == "move_to":
                    self._go_to(rig, finite_vector(args, "target"))
                elif kind == "jog":
                    self._run_jog(rig, *args)
                elif kind == "lower":
                    self._run_lower(rig, *args)
                elif kind == "home":
                    stage.home()
                elif kind == "unlock":
                    try:
                        stage.unlock()
                    except DeviceNotConnectedError as exc:  # the stage could not reconnect by itself
                        log.warning("unlock failed (%s): reopening the rig", exc)
                        self._reconnect(rig)
                        return
                    self._stop_reason = None
                    self.notify("Unlocked", "the stage accepts moves again", "success")
        except NotImplementedError:
            self.notify("No homing", "this stage has no homing cycle", "warning")
        except StageInterruptedError as exc:  # a hold, a cancel or an alarm ended the move short
            self._stop_reason = f"a move stopped short ({exc.reason})" if exc.reason else "a move stopped short"
            self.notify("Stopped short", f"{exc}. Press Unlock to move again", "error")
        except TactileStudioError as exc:
            self.notify("Stage", str(exc), "warning")
        except Exception as exc:  # a driver fault must not kill the motion worker
            log.exception("stage command %s failed", kind)
            self.notify("Stage error", f"{exc.__class__.__name__}: {exc}", "error")
        finally:
            self._activity = None
            if kind in ("jog", "lower"):
                self._jog_done(args[0])

    def _go_to(self, rig: Rig, target_mm: np.ndarray) -> None:
        """Go to: a target outside the travel box is refused whole (GRBL answers such a target with
        error:15), never clamped, so the machine never goes somewhere nobody typed."""
        problem = outside_box(rig.stage.limits, target_mm)
        if problem:
            shown = ", ".join(f"{v:g}" for v in target_mm)
            self.notify("Target refused", f"Go to ({shown}) mm is outside the travel box: {problem}. Nothing moved "
                        "(GRBL refuses such a target too: error:15)", "warning")
            return
        self._clamped_move(rig, target_mm, "target")

    def _clamped_move(self, rig: Rig, target_mm: np.ndarray, what: str) -> None:
        """A guarded move to ``target_mm``, clamped to the travel box (with a notice), never refused for it."""
        limits = rig.stage.limits
        target = limits.clip(target_mm)
        if np.any(np.abs(target - target_mm) > 1e-9):
            edges = ", ".join(f"{AXES[i]} {target[i]:.3f}" for i in range(3) if abs(target[i] - target_mm[i]) > 1e-9)
            self.notify("Travel limit", f"the {what} would leave the travel box: stopped at its edge ({edges} mm)",
                        "warning")
        here = np.asarray(rig.stage.position_mm, dtype=float)
        if np.max(np.abs(target - here)) < 5e-4:
            return  # already there (at the edge): nothing to move
        self._manual_stage(rig).move_to(*target)

    def _run_jog(self, rig: Rig, jog: Jog) -> None:
        """One continuous jog toward the box's edge along its axis, until released (or the deadman)."""
        if jog.should_stop():
            return  # released (or its browser went quiet) before the worker got to it
        limits, axis = rig.stage.limits, jog.axis
        here = np.asarray(rig.stage.position_mm, dtype=float)
        target = here.copy()
        target[axis] = (limits.upper if jog.direction > 0 else limits.lower)[axis]
        name = AXES[axis]
        if abs(target[axis] - here[axis]) < 5e-4:
            self.notify("Travel limit", f"already at the edge of the travel box ({name} {target[axis]:.3f} mm)",
                        "warning")
            return
        arrived = self._manual_stage(rig).jog_watched(*target, feed_mm_min=jog.feed_mm_min, stop_when=jog.should_stop)
        if arrived:
            self.notify("Travel limit", f"the jog stopped at the edge of the travel box ({name} {target[axis]:.3f} mm)",
                        "warning")
        elif jog.deadman_fired and not jog.released:
            self.notify("Jog stopped", f"no 'still held' message from the browser for {jog.deadman_s:g} s "
                        "(a slow connection, or the release was lost); press again to go on", "warning")

    def _run_lower(self, rig: Rig, probe: Jog) -> None:
        """Lower until contact: one slow guarded descent, stopped by the contact test."""
        if probe.contact is None:
            raise ValueError("lower until contact needs its contact test's settings")
        force_n, deviation_levels = probe.contact
        touching = contact_test(rig, force_n=force_n, deviation_levels=deviation_levels)
        z = lower_until_contact(self._manual_stage(rig), touching, feed_mm_min=probe.feed_mm_min,
                                cancel=lambda: probe.released)
        if z is not None:
            force = rig.force_n()
            felt = f"{force:.2f} N" if force is not None else f"the image deviates {deviation_levels:g}+ levels"
            self.notify("Contact", f"touching at z {z:.3f} mm ({felt})", "success")
        elif not probe.released:
            self.notify("No contact", f"reached the bottom of the travel (z {rig.stage.limits.z_mm[0]:.3f} mm) "
                        "without touching anything", "warning")

    def _jog_done(self, jog: Jog) -> None:
        jog.ended.set()
        with self._jog_lock:
            if self._jog is jog:
                self._jog = None

    def _manual_stage(self, rig: Rig) -> GuardedStage:
        """The rig's stage behind the contact guard: a jog presses no harder than a job may (6 N)."""
        if self._manual_guard is None or self._manual_guard[0] is not rig:
            self._manual_guard = (rig, guarded_stage(rig))  # one per rig: it caches the background
        return self._manual_guard[1]
