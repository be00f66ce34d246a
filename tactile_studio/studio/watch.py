"""Watching a collection: a throttled preview of the frames a collection job sees.

A collection on a simulated rig runs on its own simulated world (:func:`tactile_studio.data.
collect.collect` opens one from the spec), so the studio's own rig, and the live view that
shows it, stand still for the whole job. The job hands every frame it observes to a
:class:`CollectionWatch` (``make_collect_job(..., watch=...)``); the live panel asks it for
the newest one (:meth:`CollectionWatch.preview`) and shows it, with "episode i of N" and the
force, in place of the studio's rig while the job runs. The preview is throttled: a frame at
most every :data:`PREVIEW_EVERY_S` seconds (a collection observes far faster than a browser
needs to see), and the collection never waits for the browser (it only replaces a reference).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

PREVIEW_EVERY_S = 0.25  # at most four preview frames a second


@dataclass(frozen=True)
class Preview:
    """The newest frame of a collection, and where it is."""

    episode: int  # the episode's index in the dataset (0-based)
    total: int  # the episodes the dataset should hold
    step: int  # the frame's step within the episode (0: before the first action)
    frame: np.ndarray  # RGB uint8 (H, W, 3), the collection's sensor frame (native size)
    force_n: float | None  # the normal force, None where the rig measures none

    def text(self) -> str:
        force = "force not measured" if self.force_n is None or not np.isfinite(self.force_n) \
            else f"force {self.force_n:.2f} N"
        return (f"**Collection:** episode {self.episode + 1} of {self.total}, step {self.step}, {force} "
                f"(the collection's own simulated rig, at most {1 / PREVIEW_EVERY_S:g} frames a second)")


class CollectionWatch:
    """What a collection job observes, handed to the live view a few times a second."""

    def __init__(self, *, every_s: float = PREVIEW_EVERY_S, clock: Callable[[], float] = time.monotonic):
        self.every_s, self.clock = every_s, clock
        self._lock = threading.Lock()
        self._latest: Preview | None = None
        self._total = 0
        self._active = False
        self._shown_at: float | None = None  # when preview() last handed out a new frame
        self._served: Preview | None = None

    @property
    def active(self) -> bool:
        return self._active

    def begin(self, total: int) -> None:
        with self._lock:
            self._active, self._total, self._latest, self._served, self._shown_at = True, int(total), None, None, None

    def end(self) -> None:
        with self._lock:
            self._active, self._latest, self._served = False, None, None

    def observe(self, episode: int, step: int, frame: np.ndarray, force_n: float | None) -> None:
        """Called by the collection at every frame (its thread): keeps only the newest."""
        if self._active:
            self._latest = Preview(int(episode), self._total, int(step), frame, force_n)

    def preview(self) -> Preview | None:
        """The frame to show now: the newest, once at least ``every_s`` after the last one handed out;
        otherwise the one handed out last (None: no collection is running, or none has a frame yet)."""
        with self._lock:
            if not self._active:
                return None
            now = self.clock()
            latest = self._latest
            if latest is not None and latest is not self._served and (
                    self._shown_at is None or now - self._shown_at >= self.every_s):
                self._served, self._shown_at = latest, now
            return self._served
