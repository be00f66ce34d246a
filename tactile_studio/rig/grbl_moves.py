"""The moves and jogs of :class:`~tactile_studio.rig.grbl.GrblStage` (split from grbl.py by size).

``GrblMoves`` is a mixin: it uses the stage's condition variable, command lock, link, limits,
settings and lock state, and its :meth:`stop`. Every move checks its target against the travel
box before anything is sent, then polls ``?`` until GRBL is ``Idle``; one that comes to rest
short of its target raises :class:`~tactile_studio.errors.StageInterruptedError` saying where
and why (stop(), the machine's feed hold or a jog cancel from elsewhere, an alarm, a reset).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

import numpy as np

from tactile_studio.errors import (
    DeviceNotConnectedError,
    DeviceTimeoutError,
    StageAlarmError,
    StageCommandError,
    StageInterruptedError,
    TactileStudioError,
)
from tactile_studio.rig import grbl_protocol as gp
from tactile_studio.rig.base import finite_vector, jog_feed
from tactile_studio.rig.grbl_link import GrblLink
from tactile_studio.rig.grbl_session import label

log = logging.getLogger(__name__)

_INTERRUPTED_STATES = ("Hold", "Door", "Sleep", "Check")
JOG_CHECK_S = 0.02  # a continuous jog calls its stop_when() this often (a release stops it within ~this)
MAX_JOG_LINES_PER_S = 50.0  # a checked jog sends its $J= segments no faster than this (segments of >= 20 ms)
FED_JOG_POLL_S = 0.05  # a checked jog asks for the status at least this often (GRBL answers '?' at once)
_EXTERNAL_CANCEL = ("the machine ended the jog early (its feed-hold button, or a jog cancel that did not come "
                    "from this driver)")


def fmt_mm(vec) -> str:
    """``(x, y, z)`` with three decimals."""
    return "(" + ", ".join(f"{v:.3f}" for v in np.asarray(vec, dtype=float)) + ")"


class GrblMoves:
    """Moves (``move_by``, ``move_to``, ``jog``) and continuous jogs (``jog_watched``) of a GRBL stage."""
    def _check_can_move(self) -> None:
        with self._cv:
            fault = self._fault_text()
            if fault:
                raise DeviceNotConnectedError(f"{fault}. Nothing moved")
            if self._lock_reason:
                raise StageAlarmError(f"the stage is locked ({self._lock_reason}); call unlock() first. Nothing moved")

    def _idle_position(self, link: GrblLink) -> np.ndarray:
        status = link.query_status(self.config.command_timeout_s)
        self._check_can_move()
        if status.state != "Idle":
            raise StageCommandError(f"the machine is {label(status)}, not Idle; wait, cancel_jog(), or unlock() "
                                    "(a feed hold). Nothing moved")
        with self._cv:
            return self._position_now()

    def _send_jog(self, link: GrblLink, delta_or_target, *, relative: bool) -> tuple[np.ndarray, np.ndarray] | None:
        """Check and send one jog; returns (start, target) or None for a null move."""
        values = finite_vector(delta_or_target, "move" if relative else "target")
        values = np.array(gp.round_mm(values))
        self._check_can_move()
        start = self._idle_position(link)
        target = self._limits.check(start + values if relative else values)
        if np.max(np.abs(target - start)) < 5e-4:
            return None
        words = values if relative else target
        link.command(gp.jog_command(words, feed_mm_min=self.config.feed_mm_min, relative=relative),
                     self.config.command_timeout_s)
        with self._cv:
            self._jog_seq = link.status_seq  # moving until a report made after the 'ok' says otherwise
        return start, target

    def _move(self, values, *, relative: bool) -> None:
        with self._cmd_lock:
            link = self._live_link()
            with self._cv:
                stop0, cancel0 = self._stop_seq, self._cancel_seq
                self._moving = True
            try:
                sent = self._send_jog(link, values, relative=relative)
                if sent is not None:
                    self._wait_until_idle(link, *sent, stop0=stop0, cancel0=cancel0)
            finally:
                with self._cv:
                    self._moving = False

    def _arrival_tolerance_mm(self) -> float:
        """The configured tolerance, but never below one motor step (``1/$100-$102``)."""
        steps = [self._settings.get(100 + i) for i in range(3)]
        step_mm = max((1.0 / s for s in steps if s and s > 0), default=0.0)
        return max(self.config.position_tolerance_mm, step_mm + 1e-6)

    def _status_in_motion(self, link: GrblLink, stop0: int) -> gp.StatusReport | None:
        """A status report; None where stop() is resetting the board or a critical alarm halted it."""
        try:
            return link.query_status(self.config.command_timeout_s)
        except (DeviceTimeoutError, StageAlarmError):
            with self._cv:
                if self._stop_seq != stop0 or link.critical:
                    return None
            raise

    def _stop_budget_s(self) -> float:
        cfg = self.config
        return 1.5 * gp.stop_time_s(None, self._settings) + 2 * cfg.stop_timeout_s + 2 * cfg.command_timeout_s

    def _interrupted(self, target, why: str, *, lock: bool) -> StageInterruptedError:
        """The error for a move that came to rest short of ``target``; ``lock``: lock the stage for ``why``."""
        with self._cv:
            pos = self._position_now()
            if lock:
                self._add_lock(f"{why}, at {fmt_mm(pos)} mm")
            reason = self._lock_reason or why
        short = float(np.linalg.norm(np.asarray(target) - pos))
        text = f"the move to {fmt_mm(target)} mm stopped at {fmt_mm(pos)} mm, {short:.3f} mm short: {why}"
        if reason != why and why not in reason:
            text += f" ({reason})"
        return StageInterruptedError(text + "; the stage is locked until unlock()", position_mm=pos,
                                     target_mm=target, reason=why)

    def _check_stopped(self, target, stop0: int) -> None:
        """Raise the interrupted error once stop() (from another thread) has finished halting."""
        with self._cv:
            if self._stop_seq == stop0:
                if not self._lock_reason:
                    return
                reason = self._lock_reason
            else:
                self._cv.wait_for(lambda: self._stopping == 0, self._stop_budget_s())
                reason = "stop() halted it"
        raise self._interrupted(target, reason, lock=False)

    def _wait_until_idle(self, link: GrblLink, start, target, *, stop0: int, cancel0: int) -> None:
        cfg = self.config
        timeout_s = 1.5 * gp.move_time_s(target - start, feed_mm_min=cfg.feed_mm_min, settings=self._settings)
        deadline = time.monotonic() + timeout_s + cfg.motion_margin_s
        while True:
            status = self._status_in_motion(link, stop0)
            self._check_stopped(target, stop0)  # a stop, an alarm or a reset
            if status is not None and status.state == "Idle":
                with self._cv:
                    pos, cancelled = self._position_now(), self._cancel_seq != cancel0
                if cancelled or np.max(np.abs(pos - target)) <= self._arrival_tolerance_mm():
                    return
                raise self._interrupted(target, _EXTERNAL_CANCEL, lock=True)
            if status is not None and status.state in _INTERRUPTED_STATES:
                self.stop()
                raise self._interrupted(target, f"the machine went to {label(status)} during the move", lock=False)
            if time.monotonic() > deadline:
                link.write(gp.JOG_CANCEL)
                raise DeviceTimeoutError(f"the move to {fmt_mm(target)} mm did not finish in time; jog cancelled")
            with self._cv:
                self._cv.wait_for(lambda: self._stop_seq != stop0 or link.fault, cfg.poll_interval_s)

    def move_by(self, dx: float, dy: float, dz: float) -> None:
        """Jog by (dx, dy, dz) mm (``$J=G91``) and block until idle; StageLimitError before sending if out of bounds.

        Raises:
            StageInterruptedError: it came to rest short of the target (stop(), the machine's feed
                hold, an alarm); the message says where and why.
        """
        self._move((dx, dy, dz), relative=True)

    def move_to(self, x: float, y: float, z: float) -> None:
        """Jog to (x, y, z) mm in machine coordinates (``$J=G53``) and block until idle; raises as :meth:`move_by`."""
        self._move((x, y, z), relative=False)

    def jog(self, dx: float, dy: float, dz: float) -> None:
        """Start a checked relative jog and return at once (for a held UI button); see :meth:`cancel_jog`."""
        with self._cmd_lock:
            link = self._live_link()
            self._send_jog(link, (dx, dy, dz), relative=True)
        try:
            link.query_status(self.config.command_timeout_s)  # so that state reads "moving" at once
        except TactileStudioError as exc:
            log.debug("status after a jog: %s", exc)

    def cancel_jog(self) -> None:
        """Jog cancel (0x85): decelerate and drop queued jogs; a waiting move_by returns early."""
        with self._cv:
            self._cancel_seq += 1
        self._live_link().write(gp.JOG_CANCEL)

    @property
    def max_feed_mm_min(self) -> float:
        """The slowest axis's max rate (``$110-$112``), mm/min; the configured feed where unreported."""
        rates = [self._settings.get(110 + i) for i in range(3)]
        known = [r for r in rates if r is not None and r > 0]
        return min(known) if known else self.config.feed_mm_min

    def _jog_speed_cap_mm_min(self, target, every_mm: float) -> float:
        """The feed at which a jog checked every JOG_CHECK_S, then cancelled, stops within ``every_mm``."""
        if not math.isfinite(every_mm):
            return math.inf
        with self._cv:
            here = self._position_now()
        axes = [i for i in range(3) if abs(float(target[i]) - float(here[i])) > 1e-6] or [0, 1, 2]
        accel = min(self._settings.get(120 + i, 10.0) for i in axes)  # mm/s^2; GRBL's default is 10
        return 60.0 * gp.stopping_speed_mm_s(every_mm, accel_mm_s2=accel, check_s=JOG_CHECK_S)

    def jog_watched(self, x: float, y: float, z: float, *, feed_mm_min: float, stop_when: Callable[[], bool],
                    every_mm: float = math.inf) -> bool:
        """A jog toward (x, y, z) mm in machine coordinates, cancelled (0x85) when
        ``stop_when()`` says so; see :class:`~tactile_studio.rig.base.JoggingStage`.

        ``stop_when()`` runs every JOG_CHECK_S; after a cancel the machine ramps down at its
        ``$12x``. Without ``every_mm`` (a hold-to-jog) the jog is one ``$J=`` line. A checked
        jog (finite ``every_mm``: the contact guard's descent, a probe) goes as short ``$J=``
        segments (half ``every_mm``, or 20 ms of travel where that is longer) that GRBL's
        planner blends into one motion, sent two ahead of where the machine should be (as
        GRBL's jogging.md describes for joysticks): should this host stall, the machine stops
        by itself two segments past the last check. Its feed is also capped so that a check
        plus the ramp down stay within ``every_mm``.
        Returns False after a cancel, the machine Idle again; True on arrival. Raises
        StageInterruptedError where the machine came to rest elsewhere (stop(), its feed hold).
        """
        with self._cmd_lock:
            link = self._live_link()
            with self._cv:
                stop0 = self._stop_seq
                self._moving = True
            try:
                feed = jog_feed(feed_mm_min, self.max_feed_mm_min)
                target = self._limits.check(gp.round_mm(finite_vector((x, y, z), "target")))
                cap = self._jog_speed_cap_mm_min(target, every_mm)
                if cap < feed:
                    log.info("jog feed %.0f mm/min capped to %.0f so a check and the ramp down stay within %.3g mm",
                             feed, cap, every_mm)
                    feed = max(1.0, cap)
                self._check_can_move()
                start = self._idle_position(link)
                if np.max(np.abs(target - start)) < 5e-4:
                    return True
                segment_mm = max(every_mm / 2, feed / 60.0 / MAX_JOG_LINES_PER_S) if math.isfinite(every_mm) else math.inf
                return self._watch_jog(link, start, target, stop_when=stop_when, feed_mm_min=feed, stop0=stop0,
                                       segment_mm=segment_mm)
            finally:
                with self._cv:
                    self._moving = False

    def _watch_jog(self, link: GrblLink, start, target, *, stop_when: Callable[[], bool], feed_mm_min: float,
                   stop0: int, segment_mm: float) -> bool:
        cfg = self.config
        path = target - start
        length = float(np.linalg.norm(path))
        n = max(1, math.ceil(length / segment_mm - 1e-9)) if math.isfinite(segment_mm) else 1
        unit = path / length
        speed = feed_mm_min / 60.0  # mm/s
        timeout_s = 1.5 * gp.move_time_s(path, feed_mm_min=feed_mm_min, settings=self._settings) + cfg.motion_margin_s
        # A fed jog polls often: where the machine really is bounds how far ahead segments go.
        poll_s = cfg.poll_interval_s if n == 1 else min(cfg.poll_interval_s, FED_JOG_POLL_S)
        tolerance = self._arrival_tolerance_mm()
        t0 = time.monotonic()  # when the machine would have been at start, at the feed all along
        deadline = t0 + timeout_s
        known_mm, known_t = 0.0, t0  # progress along the path at the latest status report, and when
        sent, next_poll = 0, 0.0
        while True:
            if stop_when():
                if sent:
                    self.cancel_jog()
                    self._wait_idle_after_cancel(link, target, stop0)
                return False
            now = time.monotonic()
            due = self._segments_due(n, length, speed, t0, known_mm, known_t, now)
            # A fresh report before each further segment: after the machine's own feed hold (which
            # cancels a jog and flushes GRBL's planner) a new $J= would start the machine again.
            if sent and (now >= next_poll or sent < due):
                next_poll = now + poll_s
                status = self._status_in_motion(link, stop0)
                self._check_stopped(target, stop0)
                with self._cv:
                    pos = self._position_now()
                known_mm, known_t = float(np.dot(pos - start, unit)), time.monotonic()
                if status is not None and status.state == "Idle":
                    last = target if sent == n else start + path * (sent / n)
                    if np.max(np.abs(pos - np.array(gp.round_mm(last)))) > tolerance:
                        raise self._interrupted(target, _EXTERNAL_CANCEL, lock=True)
                    if sent == n:
                        return True
                    # this host fell behind and the machine waited at the last segment: go on from there
                    t0, deadline = known_t - known_mm / speed, now + timeout_s
                elif status is not None and status.state in _INTERRUPTED_STATES:
                    self.stop()
                    raise self._interrupted(target, f"the machine went to {label(status)} during the jog", lock=False)
                if now > deadline:
                    self.cancel_jog()
                    raise DeviceTimeoutError(f"the jog to {fmt_mm(target)} mm did not finish in time; jog cancelled")
                due = self._segments_due(n, length, speed, t0, known_mm, known_t, time.monotonic())
            while sent < due:  # keep the planner two segments ahead, never more
                sent += 1
                point = target if sent == n else start + path * (sent / n)
                line = gp.jog_command(gp.round_mm(point), feed_mm_min=feed_mm_min, relative=False)
                link.command(line, cfg.command_timeout_s)
            with self._cv:
                self._cv.wait_for(lambda: self._stop_seq != stop0 or link.fault, JOG_CHECK_S)
                if link.fault:
                    raise DeviceNotConnectedError(link.fault)
            self._check_stopped(target, stop0)

    @staticmethod
    def _segments_due(n: int, length: float, speed: float, t0: float, known_mm: float, known_t: float,
                      now: float) -> int:
        """How many of the ``n`` segments should have been sent: two ahead of where the machine
        should be (at the feed since ``t0``, and no further than the feed since the latest report)."""
        if n == 1:
            return 1
        expected_mm = min((now - t0) * speed, known_mm + (now - known_t) * speed)
        return min(n, int(expected_mm * n / length) + 2)

    def _wait_idle_after_cancel(self, link: GrblLink, target, stop0: int) -> None:
        """After 0x85: poll until GRBL has ramped down and reports Idle."""
        cfg = self.config
        deadline = time.monotonic() + self._stop_budget_s() + cfg.motion_margin_s
        while True:
            status = self._status_in_motion(link, stop0)
            self._check_stopped(target, stop0)
            if status is not None and status.state == "Idle":
                return
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(f"GRBL did not come to Idle after a jog cancel (it reports {label(status)})")
            link.pause(min(0.02, cfg.poll_interval_s))
