"""The studio's shared state: what panels know of each other, and the one lock on the hardware.

Panels never call each other. They read and change a :class:`StudioState`: the rig (and
whether a job has borrowed it), the :class:`HardwareLock` that lets one driver move the
stage at a time, a motion worker that runs stage commands off the GUI threads, a tiny
event bus (``on`` / ``emit``) and notifications.

The rig is in one of three conditions: open (``rig`` is the Rig), lent (a job closed it to
open the devices itself; ``Sample.stage_state == "lent"``) or faulted (closed, and it could
not be reopened: ``"fault"``). A fault never sticks: Unlock tries to reopen the rig each
time it is pressed, and an open rig whose stage cannot be unlocked (a lost port that does
not come back by itself) is closed and reopened the same way.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tactile_studio.errors import ConfigError, DeviceNotConnectedError, StageInterruptedError, TactileStudioError
from tactile_studio.rig import Rig, open_rig
from tactile_studio.rig.base import AXES, finite_vector
from tactile_studio.rig.contact import contact_test, guarded_stage, lower_until_contact
from tactile_studio.rig.guard import FALLBACK_MAX_FEED_MM_MIN, GuardedStage

log = logging.getLogger(__name__)

JOG_OWNER = "jog"
MAX_PENDING_MOVES = 3  # clicks beyond this while the stage is busy are dropped, not queued up
# A continuous jog stops by itself when no "still held" message came for this long: a lost
# release (a closed tab, a dropped message, a stalled connection) never leaves the stage running.
JOG_DEADMAN_S = 0.5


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


@dataclass(frozen=True)
class Sample:
    """What the render thread draws: one consistent look at the rig."""

    frame: np.ndarray | None  # RGB uint8 (H, W, 3) native, None while a job has borrowed the rig
    background: np.ndarray | None  # RGB uint8 (H, W, 3) no-contact frame
    position_mm: np.ndarray | None  # (3,)
    stage_state: str  # idle | moving | locked | fault | lent
    force_n: float | None  # load cell where the rig has one
    object_pos_mm: np.ndarray | None = None  # simulator ground truth, for the 3D view only
    object_quat: np.ndarray | None = None  # (4,) w, x, y, z
    time_s: float = 0.0


class StudioState:
    """Everything the panels share.

    Args:
        rig: the open rig the studio drives (the studio closes it).
        workspace: the recordings folder: ``goals/``, ``datasets/``, ``models/``, ``runs/``.
        cancel_jobs: called by :meth:`emergency_stop` to cancel whatever job is running.
    """

    def __init__(self, rig: Rig, workspace: Path, *, cancel_jobs: Callable[[], object] | None = None):
        self.spec = rig.spec
        self.task = rig.task
        self.is_simulated = rig.is_simulated
        self.limits = rig.stage.limits
        self.start_mm = rig.start_mm
        self.native_size: tuple[int, int] = tuple(rig.sensor.native_size)  # type: ignore[assignment]
        self.workspace = Path(workspace)
        for sub in ("goals", "datasets", "models", "runs"):
            folder = self.workspace / sub
            if folder.exists() and not folder.is_dir():
                raise ConfigError(f"{folder} is a file, but the studio keeps its {sub} there: move it away "
                                  "or choose another --workspace")
            folder.mkdir(parents=True, exist_ok=True)
        self.hardware = HardwareLock()
        self.cancel_jobs = cancel_jobs or (lambda: None)
        self.active_goal: str | None = None
        self._rig: Rig | None = rig
        self._manual_guard: tuple[Rig, GuardedStage] | None = None
        self._lent = False  # a job has closed the rig to open the devices itself
        self._fault: str | None = None  # why the rig is closed and could not be reopened
        self._background = rig.sensor.background()
        self._swap = threading.Lock()  # held while reading the rig and while swapping it out
        self._stop_on_return = False
        self._listeners: dict[str, list[Callable]] = defaultdict(list)
        self._notify_sink: Callable[[str, str, str], None] | None = None
        self._moves: queue.Queue = queue.Queue()
        self._jog: Jog | None = None  # the continuous jog (or probe) posted last, until it ends
        self._jog_lock = threading.Lock()
        self._closed = threading.Event()
        self._motion = threading.Thread(target=self._motion_loop, name="studio-motion", daemon=True)
        self._motion.start()

    # -- paths --------------------------------------------------------------------------
    @property
    def goals_dir(self) -> Path:
        return self.workspace / "goals"

    @property
    def datasets_dir(self) -> Path:
        return self.workspace / "datasets"

    @property
    def runs_dir(self) -> Path:
        return self.workspace / "runs"

    @property
    def models_dir(self) -> Path:
        return self.workspace / "models"

    # -- events and notifications ----------------------------------------------------------
    def on(self, topic: str, fn: Callable) -> None:
        """Call ``fn(payload)`` whenever ``topic`` is emitted (topics: goals, active_goal, datasets, stopped)."""
        self._listeners[topic].append(fn)

    def emit(self, topic: str, payload=None) -> None:
        for fn in list(self._listeners[topic]):
            try:
                fn(payload)
            except Exception:  # one broken listener must not silence the others
                log.exception("listener of %r failed", topic)

    def set_notify_sink(self, sink: Callable[[str, str, str], None]) -> None:
        self._notify_sink = sink

    def notify(self, title: str, body: str, level: str = "info") -> None:
        """Show a notification in every browser (level: info, success, warning, error)."""
        (log.warning if level in ("warning", "error") else log.info)("%s: %s", title, body)
        if self._notify_sink is not None:
            self._notify_sink(title, body, level)

    def set_active_goal(self, name: str | None) -> None:
        self.active_goal = name
        self.emit("active_goal", name)

    # -- the rig ------------------------------------------------------------------------
    @property
    def rig(self) -> Rig | None:
        """The rig, or None while a job has borrowed the hardware (:meth:`lend_rig`) or after a fault."""
        return self._rig

    @property
    def fault(self) -> str | None:
        """Why the rig is closed and could not be reopened (None when it is open or lent)."""
        return self._fault

    def why_no_rig(self) -> str:
        """What to tell a user whose action needs the rig while there is none."""
        if self._fault is not None:
            return f"the rig is disconnected ({self._fault}); press Unlock to reconnect"
        return "the hardware is lent to a job; wait or press STOP"

    def read_frame(self) -> np.ndarray | None:
        """A fresh native frame, RGB uint8 (H, W, 3), or None while the rig is lent."""
        with self._swap:
            return None if self._rig is None else self._rig.sensor.read()

    def sample(self, *, with_truth: bool = False) -> Sample:
        """One look at the rig for the render thread (``with_truth``: also the simulator's object pose)."""
        with self._swap:
            rig = self._rig
            if rig is None:
                state = "fault" if self._fault is not None else "lent"
                return Sample(None, self._background, None, state, None, time_s=time.monotonic())
            frame = rig.sensor.read()
            truth = rig.ground_truth() if (with_truth and rig.is_simulated) else None
            return Sample(frame=frame, background=self._background, position_mm=np.asarray(rig.stage.position_mm),
                          stage_state=rig.stage.state, force_n=rig.force_n(),
                          object_pos_mm=None if truth is None else truth.object_pos_mm,
                          object_quat=None if truth is None else truth.object_quat, time_s=time.monotonic())

    @contextlib.contextmanager
    def lend_rig(self) -> Iterator[None]:
        """Close the studio's rig for a job that opens the hardware itself, then reopen it.

        Only for hardware (a second simulated rig is a separate world and needs no lending).
        The caller holds the hardware lock, so no jog is in flight. Whatever the job does
        (returns, raises, loses the port), the hardware is handed back on the way out: the
        rig reopened, or, when it cannot be, the ``fault`` state that Unlock retries from.
        Reopening never raises, so the job's own error (if any) is the one reported.
        """
        with self._swap:
            rig, self._rig = self._rig, None
            self._lent = True
        self._close_quietly(rig)
        try:
            yield
        finally:
            self._reopen(after="the job")

    def _close_quietly(self, rig: Rig | None) -> None:
        if rig is None:
            return
        try:
            rig.close()
        except Exception:  # a vanished device may fail to close; it is gone either way
            log.warning("closing the rig failed", exc_info=True)

    def _reopen(self, *, after: str) -> bool:
        """Open the rig again (after a lend, or on Unlock after a fault); False, and ``fault``, if it fails."""
        try:
            rig = open_rig(self.spec)
        except Exception as exc:
            reason = str(exc) if isinstance(exc, TactileStudioError) else f"{exc.__class__.__name__}: {exc}"
            with self._swap:
                self._rig, self._lent, self._fault = None, False, reason
            self._stop_on_return = False  # the next Unlock is the user's explicit unlock
            log.warning("could not reopen %s after %s: %s", self.spec, after, reason)
            self.notify("Rig disconnected", f"{self.spec} could not be reopened after {after}: {reason}. "
                        "Press Unlock to try again.", "error")
            return False
        if self._stop_on_return:  # STOP was pressed while the job had the machine
            self._stop_on_return = False
            try:
                rig.stage.stop()
            except Exception:
                log.exception("stop after reopening failed")
        with self._swap:
            self._rig, self._lent, self._fault = rig, False, None
        return True

    def _reconnect(self, rig: Rig | None) -> None:
        """Unlock after a fault: close what is left of the rig and open it again (motion worker, lock held)."""
        if rig is not None:
            with self._swap:
                self._rig, self._fault = None, "reconnecting"
            self._close_quietly(rig)
        if self._reopen(after="Unlock"):
            self.notify("Reconnected", f"{self.spec} is open again; the stage accepts moves", "success")

    # -- motion: GUI callbacks post, this worker moves -----------------------------------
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

    def stage_max_feed_mm_min(self) -> float:
        """The fastest jog feed the stage allows, mm/min (the feed control's upper bound)."""
        rig = self._rig
        return float(getattr(rig.stage, "max_feed_mm_min", FALLBACK_MAX_FEED_MM_MIN)) if rig else FALLBACK_MAX_FEED_MM_MIN

    def measures_force(self) -> bool:
        """Whether the rig has a load cell (the contact test and the guard use force, else the image)."""
        rig = self._rig
        return rig.force_n() is not None if rig is not None else self.is_simulated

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
                if kind == "move_by":
                    here = np.asarray(stage.position_mm, dtype=float)
                    self._clamped_move(rig, here + finite_vector(args, "move"), "step")
                elif kind == "move_to":
                    self._clamped_move(rig, finite_vector(args, "target"), "target")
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
                    self.notify("Unlocked", "the stage accepts moves again", "success")
        except NotImplementedError:
            self.notify("No homing", "this stage has no homing cycle", "warning")
        except StageInterruptedError as exc:  # a hold, a cancel or an alarm ended the move short
            self.notify("Stopped short", f"{exc}. Press Unlock to move again", "error")
        except TactileStudioError as exc:
            self.notify("Stage", str(exc), "warning")
        except Exception as exc:  # a driver fault must not kill the motion worker
            log.exception("stage command %s failed", kind)
            self.notify("Stage error", f"{exc.__class__.__name__}: {exc}", "error")
        finally:
            if kind in ("jog", "lower"):
                self._jog_done(args[0])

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

    def emergency_stop(self) -> None:
        """STOP: halt the stage now, drop queued moves, cancel the running job.

        Runs in the caller's thread on purpose: a stop must not wait behind the moves it halts.
        The stage stays locked until Unlock.
        """
        self.cancel_pending_moves()
        jog = self._jog
        if jog is not None:
            jog.release()  # the stop below halts it; released, it never restarts after Unlock
        rig = self._rig
        if rig is not None:
            try:
                rig.stage.stop()
            except Exception as exc:
                log.exception("stop failed")
                self.notify("STOP failed", f"{exc.__class__.__name__}: {exc}; use the machine's hardware stop", "error")
        elif self._lent:
            self._stop_on_return = True  # the reopened stage comes back locked
        self.cancel_jobs()
        self.emit("stopped")
        self.notify("STOPPED", "the stage is locked; press Unlock to move again", "error")

    def close(self) -> None:
        self._closed.set()
        self._motion.join(timeout=5)
        with self._swap:
            rig, self._rig = self._rig, None
        if rig is not None:
            rig.close()
