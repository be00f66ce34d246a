"""The studio's shared state: what panels know of each other, and the one lock on the hardware.

Panels never call each other. They read and change a :class:`StudioState`: the rig (and
whether a job has borrowed it), the :class:`~tactile_studio.studio.motion.HardwareLock` that
lets one driver move the stage at a time, a motion worker that runs stage commands off the
GUI threads (:class:`~tactile_studio.studio.motion.MotionWorker`, in
:mod:`~tactile_studio.studio.motion` with the lock and the jogs), a tiny event bus (``on`` /
``emit``) and notifications.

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

from tactile_studio.errors import ConfigError, TactileStudioError
from tactile_studio.fileio import check_directory_path
from tactile_studio.rig import Rig, open_rig
from tactile_studio.rig.base import lift_after_failure
from tactile_studio.rig.guard import FALLBACK_MAX_FEED_MM_MIN, GuardedStage
from tactile_studio.studio.machine import MachineState, StopHistory, machine_state
from tactile_studio.studio.motion import HardwareLock, Jog, MotionWorker, driver_of
from tactile_studio.studio.watch import CollectionWatch
from tactile_studio.wording import for_studio

log = logging.getLogger(__name__)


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
    lock_reason: str | None = None  # the driver's reason for a lock (GRBL: the alarm), where it has one
    controller_state: str | None = None  # the controller's own state word (GRBL's Hold, Alarm...)


class StudioState(MotionWorker):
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
        # what a collection on its own simulated rig records, for the live view (studio/watch.py)
        self.collection = CollectionWatch()
        self.workspace = Path(workspace)
        check_directory_path(self.workspace, option="--workspace", what="the studio's workspace folder "
                             "(it is created if missing)")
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
        self._activity: str | None = None  # the motion worker's running command (the badge's Jog or Run)
        self._stop_reason: str | None = None  # what stopped the stage, as the studio knows it (STOP, a short move)
        self._halting = False  # STOP is running
        self.stops = StopHistory()
        self._listeners: dict[str, list[Callable]] = defaultdict(list)
        self._notify_sink: Callable[[str, str, str], None] | None = None
        self._others_sink: Callable[[str, str, str, int], None] | None = None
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

    def set_notify_sink(self, sink: Callable[[str, str, str], None],
                        others: Callable[[str, str, str, int], None] | None = None) -> None:
        """Where notifications go: ``sink`` for every browser; ``others`` for all but one (see :meth:`notify`)."""
        self._notify_sink, self._others_sink = sink, others

    def notify(self, title: str, body: str, level: str = "info", *, skip_client: int | None = None) -> None:
        """Show a notification in every browser (level: info, success, warning, error), or in every
        browser but ``skip_client`` (the tab whose own change it reports)."""
        body = for_studio(body)  # the driver's "call unlock()" is the studio's "press Unlock"
        (log.warning if level in ("warning", "error") else log.info)("%s: %s", title, body)
        if skip_client is not None and self._others_sink is not None:
            self._others_sink(title, body, level, skip_client)
        elif self._notify_sink is not None:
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
            driver = driver_of(rig.stage)
            return Sample(frame=frame, background=self._background, position_mm=np.asarray(rig.stage.position_mm),
                          stage_state=rig.stage.state, force_n=rig.force_n(),
                          object_pos_mm=None if truth is None else truth.object_pos_mm,
                          object_quat=None if truth is None else truth.object_quat, time_s=time.monotonic(),
                          lock_reason=getattr(driver, "lock_reason", None),
                          controller_state=getattr(driver, "controller_state", None))

    def machine(self, sample: Sample) -> MachineState:
        """The machine's state for the badge and the controls (and the stop history, which it keeps)."""
        state = machine_state(sample.stage_state, activity=self._activity, owner=self.hardware.owner,
                              lock_reason=sample.lock_reason, controller=sample.controller_state,
                              fault=self._fault, stop_reason=self._stop_reason, halting=self._halting)
        self.stops.observe(state)
        return state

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

    def stage_max_feed_mm_min(self) -> float:
        """The fastest jog feed the stage allows, mm/min (the feed control's upper bound)."""
        rig = self._rig
        return float(getattr(rig.stage, "max_feed_mm_min", FALLBACK_MAX_FEED_MM_MIN)) if rig else FALLBACK_MAX_FEED_MM_MIN

    def measures_force(self) -> bool:
        """Whether the rig has a load cell (the contact test and the guard use force, else the image)."""
        rig = self._rig
        return rig.force_n() is not None if rig is not None else self.is_simulated

    def lift_clear(self) -> bool:
        """After a job failed: lift the sensor straight up, clear of the object, unless the stage
        is stopped (locked after a STOP or an alarm: it stays put) or lost; True if it lifted."""
        rig = self._rig
        if rig is None:
            return False
        return lift_after_failure(rig.stage, None if rig.start_mm is None else rig.start_mm[2]) is not None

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
        self._stop_reason = f"STOP was pressed at {time.strftime('%H:%M:%S')}"
        if rig is not None:
            self._halting = True
            try:
                rig.stage.stop()
            except Exception as exc:
                log.exception("stop failed")
                self.notify("STOP failed", f"{exc.__class__.__name__}: {exc}; use the machine's hardware stop", "error")
            finally:
                self._halting = False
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
