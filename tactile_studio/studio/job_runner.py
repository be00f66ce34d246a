"""The job runner: :class:`JobRunner` runs one :class:`Job` at a time in a worker thread.

A job is a plain function ``run(progress, cancel) -> result``: ``progress(dict)`` reports
(see :mod:`tactile_studio.studio.job_defs` for the keys) and ``cancel`` is a
``threading.Event`` the job checks. The runner owns the thread and the states::

    idle --submit--> running --cancel()--> cancelling --> cancelled
                        |--> done                  (returned normally)
                        '--> failed                (raised; the reason becomes a notification,
                                                    after ``after_failure``: the studio lifts the sensor)

A job that drives the studio's stage (``uses_hardware``) holds the studio's hardware lock
for its whole run, so jog clicks are refused meanwhile. However the job ends (returns,
raises, is cancelled, loses a device) the lock is handed back and the status leaves
``running``; a job that borrowed the devices hands them back through
:meth:`~tactile_studio.studio.state.StudioState.lend_rig`, which reopens them or leaves the
``fault`` that Unlock retries.

The Jobs panel that launches jobs and shows their :class:`JobStatus` is in
:mod:`~tactile_studio.studio.jobs`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from tactile_studio.errors import TactileStudioError
from tactile_studio.studio.motion import HardwareBusyError, HardwareLock

log = logging.getLogger(__name__)

RUNNING_STATES = ("running", "cancelling")


class JobBusyError(TactileStudioError, RuntimeError):
    """A job is already running; cancel it or wait."""


@dataclass(frozen=True)
class Job:
    """A unit of long work: ``run(progress, cancel) -> result``."""

    name: str
    run: Callable[[Callable[[dict], None], threading.Event], Any]
    uses_hardware: bool = False  # drives the studio's stage: holds the hardware lock while it runs
    kind: str = "job"  # collect | train | mpc | centroid | same-start: lets panels react to the kind that finished


@dataclass(frozen=True)
class JobStatus:
    """A snapshot of the runner, safe to hand to any thread."""

    state: str = "idle"  # idle | running | cancelling | done | cancelled | failed
    name: str | None = None
    kind: str | None = None
    progress: dict = field(default_factory=dict)
    result: Any = None
    error: str | None = None
    started_s: float | None = None
    finished_s: float | None = None

    @property
    def running(self) -> bool:
        return self.state in RUNNING_STATES


class JobRunner:
    """Runs one job at a time in a worker thread and tells subscribers about every change.

    Args:
        hardware: the studio's hardware lock, taken for jobs with ``uses_hardware``.
        hardware_timeout_s: how long a hardware job waits for a jog in flight to finish.
        after_failure: called when a hardware job raised, before the failure is reported and
            while the job still holds the hardware lock (the studio lifts the sensor there).
    """

    def __init__(self, hardware: HardwareLock | None = None, *, hardware_timeout_s: float = 2.0,
                 after_failure: Callable[[Job], None] | None = None):
        self.hardware = hardware
        self.after_failure = after_failure
        self.hardware_timeout_s = hardware_timeout_s
        self._lock = threading.Lock()
        self._status = JobStatus()
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self._listeners: list[Callable[[JobStatus], None]] = []

    @property
    def status(self) -> JobStatus:
        return self._status

    def subscribe(self, fn: Callable[[JobStatus], None]) -> None:
        """Call ``fn(status)`` after every change (from the worker thread or the caller's)."""
        self._listeners.append(fn)

    def submit(self, job: Job) -> None:
        """Start ``job`` now, or raise JobBusyError / HardwareBusyError without starting it."""
        with self._lock:
            if self._status.running:
                raise JobBusyError(f"{self._status.name!r} is running; cancel it or wait for it to finish")
            if job.uses_hardware and self.hardware is not None:
                if not self.hardware.acquire(job.name, self.hardware_timeout_s):
                    raise HardwareBusyError(f"the stage is in use by {self.hardware.owner}; try again when it stops")
            self._cancel = threading.Event()
            self._status = JobStatus(state="running", name=job.name, kind=job.kind, started_s=time.time())
            self._thread = threading.Thread(target=self._run, args=(job, self._cancel), name=f"job-{job.kind}",
                                            daemon=True)
            self._thread.start()
        self._publish()

    def cancel(self) -> bool:
        """Ask the running job to stop; True if there was one."""
        with self._lock:
            if self._status.state != "running":
                return False
            self._cancel.set()
            self._status = replace(self._status, state="cancelling")
        self._publish()
        return True

    def wait(self, timeout_s: float | None = None) -> JobStatus:
        """Block until the current job ends (or the timeout passes); returns the status."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
        return self._status

    def _progress(self, info: dict) -> None:
        with self._lock:
            if not self._status.running:
                return
            self._status = replace(self._status, progress=dict(info))
        self._publish()

    def _run(self, job: Job, cancel: threading.Event) -> None:
        result, error = None, None
        try:
            result = job.run(self._progress, cancel)
        except BaseException as exc:  # every failure becomes a status, never a dead thread
            if not cancel.is_set():
                log.exception("job %s failed", job.name)
            error = f"{exc.__class__.__name__}: {exc}" if not isinstance(exc, TactileStudioError) else str(exc)
            if job.uses_hardware and self.after_failure is not None:
                try:
                    self.after_failure(job)
                except Exception:
                    log.exception("making the stage safe after job %s failed", job.name)
        finally:
            if job.uses_hardware and self.hardware is not None:
                try:
                    self.hardware.release(job.name)
                except RuntimeError:  # never leave the status "running" over a bookkeeping error
                    log.exception("job %s could not release the hardware lock", job.name)
        state = "cancelled" if cancel.is_set() else ("failed" if error else "done")
        with self._lock:
            self._status = replace(self._status, state=state, result=result, error=error, finished_s=time.time())
        self._publish()

    def _publish(self) -> None:
        status = self._status
        for fn in list(self._listeners):
            try:
                fn(status)
            except Exception:
                log.exception("job listener failed")
