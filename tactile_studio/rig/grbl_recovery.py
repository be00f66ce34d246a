"""Stop, unlock and home of :class:`~tactile_studio.rig.grbl.GrblStage` (split from grbl.py by size).

``GrblRecovery`` is a mixin, as :class:`~tactile_studio.rig.grbl_moves.GrblMoves` is: it uses
the stage's condition variable, command lock, link, settings and lock state, its
``_add_lock``, ``_fault_text``, ``_position_now``, ``_live_link`` and ``reconnect``. Here:
halting the machine (:meth:`GrblRecovery.stop`: feed hold, then a reset only where one is
needed, through :func:`~tactile_studio.rig.grbl_session.halt`) and bringing it back into
service (:meth:`GrblRecovery.unlock`, :meth:`GrblRecovery.home`). The connection and the
state are in :mod:`~tactile_studio.rig.grbl`.
"""

from __future__ import annotations

import logging

from tactile_studio.errors import DeviceTimeoutError, StageAlarmError, StageCommandError, TactileStudioError
from tactile_studio.rig import grbl_protocol as gp
from tactile_studio.rig.grbl_link import GrblLink
from tactile_studio.rig.grbl_moves import fmt_mm
from tactile_studio.rig.grbl_session import halt, label, soft_reset

log = logging.getLogger(__name__)

_STOPPED = "stopped by stop()"  # the start of every lock reason stop() writes
_HALTING = "stopped by stop() (halting)"  # ... and its placeholder while it halts


class GrblRecovery:
    """``stop`` (halt, then locked), ``unlock`` (clear a stop or alarm; reconnect a lost port) and ``home``."""

    def stop(self) -> None:
        """Emergency stop: feed hold, wait until the machine is at rest, reset only where that is
        needed (a held G-code motion; a machine still moving past its ramp-down time); then
        locked until :meth:`unlock`. Never raises; the lock reason says what happened."""
        cfg = self.config
        with self._cv:
            self._stop_seq += 1
            self._stopping += 1
            if _STOPPED not in (self._lock_reason or ""):
                self._add_lock(_HALTING)
            link, homing = self._link, self._homing
            fault = self._fault_text()
            self._cv.notify_all()
        how = "the stop was interrupted; if the machine moves, use its own feed-hold or reset button"
        try:
            if fault:
                how = f"no port to send it on ({fault}); if the machine moves, use its own feed-hold or reset button"
            else:
                done = halt(link, settings=self._settings, homing=homing, slack_s=cfg.stop_timeout_s,
                            command_timeout_s=cfg.command_timeout_s)
                how = done.how
                if done.reset and not done.at_rest:
                    log.warning("stop(): %s", how)  # a reset that cost the position
                else:
                    log.info("stop(): %s", how)
        except TactileStudioError as exc:
            how = f"the stop could not finish ({exc}); if the machine moves, use its own feed-hold or reset button"
            log.error("stop(): %s", how)
        finally:
            with self._cv:
                self._stopping -= 1
                text = f"{_STOPPED} at {fmt_mm(self._position_now())} mm: {how}"
                reason = self._lock_reason or _HALTING
                self._lock_reason = reason.replace(_HALTING, text) if _HALTING in reason else reason
                self._cv.notify_all()

    def unlock(self) -> None:
        """Clear a stop or alarm so that moves are accepted again; after a lost port, reconnect
        first (every time it is called, until the port is back).

        GRBL 1.1 takes ``$X`` after a critical alarm (ALARM:1, ALARM:2) only after a soft reset,
        and leaves a feed hold (``Hold:0``) or ``Sleep`` only by one: unlock() resets first
        there (the machine is at rest, so the position is kept).

        Raises:
            DeviceNotConnectedError: the port is still gone (the stage stays in ``fault``).
            StageCommandError: the machine is still moving, or not Idle after unlocking.
            StageAlarmError: GRBL is still in alarm after ``$X``.
        """
        cfg = self.config
        with self._cmd_lock:
            with self._cv:
                lost = self._fault_text() is not None and not self._closed
            if lost:
                self.reconnect()
            link = self._live_link()
            status, critical = None, link.critical
            if not critical:
                try:
                    status = link.query_status(cfg.command_timeout_s)
                except DeviceTimeoutError:
                    status = None
                except StageAlarmError:
                    critical = True
            if status is not None and gp.is_moving(status):
                raise StageCommandError(f"the machine is still moving ({label(status)}); wait for it, or stop(). "
                                        "Nothing was unlocked")
            why = None
            if critical:
                why = f"ALARM:{link.alarm} halts GRBL 1.1 until a reset"
            elif status is None:
                why = "GRBL answered no status report"
            elif status.state in ("Hold", "Sleep"):
                why = f"GRBL is in {label(status)}, which only a reset leaves"
            if why:
                status = self._reset_at_rest(link, why)
            if status.state == "Alarm":
                try:
                    link.command("$X", cfg.command_timeout_s)
                except DeviceTimeoutError:  # no answer: a critical alarm whose message was lost
                    self._reset_at_rest(link, "GRBL did not answer $X")
                    link.command("$X", cfg.command_timeout_s)
                status = link.query_status(cfg.command_timeout_s)
            if status.state == "Alarm":
                raise StageAlarmError("GRBL is still in Alarm after $X")
            if status.state != "Idle":
                raise StageCommandError(f"GRBL is {label(status)} after unlocking (a safety door open?); it takes "
                                        "moves only when Idle")
            with self._cv:
                note, self._unlock_note, self._lock_reason = self._unlock_note, None, None
        if note:
            log.warning("GRBL unlocked: %s", note)
        else:
            log.info("GRBL unlocked")

    def _reset_at_rest(self, link: GrblLink, why: str) -> gp.StatusReport:
        cfg = self.config
        log.info("GRBL %s: %s; soft reset first (at rest: the position is kept)", cfg.port, why)
        if soft_reset(link, cfg.stop_timeout_s + cfg.command_timeout_s) is None:
            raise DeviceTimeoutError(f"no banner from {cfg.port} after the soft reset ({why})")
        return link.query_status(cfg.command_timeout_s)

    def home(self) -> None:
        """Run the homing cycle (``$H``); needs limit switches and ``$22=1``."""
        if self._settings.get(22, 0) == 0:
            raise StageCommandError("homing is disabled on this machine ($22=0); wire the limit switches and set $22=1")
        with self._cmd_lock:
            link = self._live_link()
            if link.critical:  # $H is ignored until the reset a critical alarm waits for
                self._reset_at_rest(link, f"ALARM:{link.alarm} halts GRBL 1.1 until a reset")
            with self._cv:
                self._homing = self._moving = True
            try:
                link.command("$H", self.config.homing_timeout_s)
            finally:
                with self._cv:
                    self._homing = self._moving = False
            with self._cv:
                self._lock_reason = self._unlock_note = None
            link.query_status(self.config.command_timeout_s)
