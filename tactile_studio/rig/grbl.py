"""GrblStage: a 3-axis CNC stage running GRBL 1.1 (or GrblHAL, FluidNC), over pyserial.

Three modules below this one: :mod:`~tactile_studio.rig.grbl_protocol` (parsing, tables,
timing; no I/O), :mod:`~tactile_studio.rig.grbl_link` (one exclusively opened port and the
reader thread that sorts everything GRBL sends) and :mod:`~tactile_studio.rig.grbl_session`
(connecting, halting, the soft reset); its moves and jogs are in
:mod:`~tactile_studio.rig.grbl_moves`, its stop, unlock and home in
:mod:`~tactile_studio.rig.grbl_recovery`. Here: the :class:`~tactile_studio.rig.base.Stage`
itself (its config, the connection, the state, info, close).

Callers send one command at a time and wait, always with a timeout. Moves are ``$J=`` jogs
followed by ``?`` polling until the machine is ``Idle`` again; a move that comes to rest
short of its target raises :class:`~tactile_studio.errors.StageInterruptedError` saying
where and why. A continuous jog (:meth:`GrblStage.jog_watched`, the studio's hold-to-jog)
is one ``$J=`` toward a target, ended by the jog-cancel byte 0x85. No target outside the
configured travel box is ever written to the port.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from tactile_studio.errors import (
    ConfigError,
    DeviceNotConnectedError,
    StageLimitError,
    TactileStudioError,
)
from tactile_studio.rig import grbl_protocol as gp
from tactile_studio.rig.base import Limits, finite_vector
from tactile_studio.rig.grbl_link import GrblLink
from tactile_studio.rig.grbl_moves import GrblMoves
from tactile_studio.rig.grbl_recovery import GrblRecovery
from tactile_studio.rig.grbl_session import Connected, handshake, label

log = logging.getLogger(__name__)

_BUSY_STATES = ("Run", "Jog", "Home")


# What the serial layer, the OS's timers and a person waiting can honour (a timeout of 1e12 s
# overflows select(); a baud beyond a few Mbaud is no UART's).
MAX_BAUD = 4_000_000
UPPER = {"feed_mm_min": (100_000.0, "mm/min"), "connect_timeout_s": (600.0, "s"), "command_timeout_s": (600.0, "s"),
         "motion_margin_s": (3600.0, "s"), "homing_timeout_s": (3600.0, "s"), "poll_interval_s": (10.0, "s"),
         "stop_timeout_s": (600.0, "s"), "position_tolerance_mm": (10.0, "mm"), "boot_wait_s": (60.0, "s")}


def _positive(obj, name: str) -> None:
    value = getattr(obj, name)
    top, unit = UPPER[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0 \
            or value > top:
        raise ConfigError(f"GrblConfig.{name} must be a positive number of at most {top:g} {unit}, got {value!r}")


@dataclass(frozen=True)
class GrblConfig:
    """How to reach and drive a GRBL stage. Only ``port`` is required."""

    port: str  # /dev/ttyUSB0, COM3, socket://host:23, rfc2217://host:port: anything serial_for_url opens
    baud: int = 115200  # GRBL 1.1's default
    feed_mm_min: float = 1000.0  # jog feed; GRBL caps it at the $110-$112 max rates
    limits: Limits | None = None  # client-side travel box; None: the machine's own (-$13x, 0)
    start_mm: tuple[float, float, float] | None = None  # start pose above the object, for jobs
    connect_timeout_s: float = 5.0  # status, banner and $$ after opening the port
    boot_wait_s: float = 2.0  # Arduino boards reboot when the port opens; probe with '?' this long before a reset
    command_timeout_s: float = 2.0  # answer (ok/error) to one line, or one status report
    motion_margin_s: float = 5.0  # added to the planned duration of a move before giving up
    homing_timeout_s: float = 120.0  # $H searches up to 1.5 x max travel per axis
    poll_interval_s: float = 0.1  # status polling while moving (GRBL suggests 5-10 Hz at most)
    stop_timeout_s: float = 2.0  # slack on top of the feed hold's computed ramp down; the banner after a reset
    position_tolerance_mm: float = 0.01  # arrival check (at least one step, 1/$10x); GRBL reports 0.001 mm

    def __post_init__(self) -> None:
        if not isinstance(self.port, str) or not self.port.strip():
            raise ConfigError(f"GrblConfig.port must name a serial port or URL such as /dev/ttyUSB0, got {self.port!r}")
        if isinstance(self.baud, bool) or not isinstance(self.baud, int) or not 0 < self.baud <= MAX_BAUD:
            raise ConfigError(f"GrblConfig.baud must be a positive integer of at most {MAX_BAUD} such as 115200, "
                              f"got {self.baud!r}")
        for name in ("feed_mm_min", "connect_timeout_s", "command_timeout_s", "motion_margin_s",
                     "homing_timeout_s", "poll_interval_s", "stop_timeout_s", "position_tolerance_mm"):
            _positive(self, name)
        if isinstance(self.boot_wait_s, bool) or not isinstance(self.boot_wait_s, (int, float)) or not (
            0 <= self.boot_wait_s <= UPPER["boot_wait_s"][0]
        ):
            raise ConfigError(f"GrblConfig.boot_wait_s must be a number from 0 to {UPPER['boot_wait_s'][0]:g} s, "
                              f"got {self.boot_wait_s!r}")
        if self.limits is not None and not isinstance(self.limits, Limits):
            raise ConfigError(f"GrblConfig.limits must be a Limits or None, got {self.limits!r}")
        if self.start_mm is not None:
            try:
                start = finite_vector(self.start_mm, "GrblConfig.start_mm")
            except StageLimitError as exc:
                raise ConfigError(str(exc)) from None
            object.__setattr__(self, "start_mm", tuple(float(v) for v in start))
            if self.limits is not None and not self.limits.contains(start):
                raise ConfigError(f"GrblConfig.start_mm {self.start_mm} lies outside the travel limits {self.limits}")


class GrblStage(GrblRecovery, GrblMoves):
    """A GRBL 1.1 stage implementing :class:`tactile_studio.rig.base.Stage`.

    Opening connects: the port is taken for exclusive use, ``?`` probes the board (a reset
    only for one that stays quiet), then ``$I`` and ``$$``; it warns when the machine is too
    slow for the paper's 1.5 Hz loop. Nothing moves on connect.

    Args:
        config: the port, feed, limits and timeouts.

    Raises:
        DevicePortBusyError: another program drives the machine (the message says how to stop it).
    """

    def __init__(self, config: GrblConfig):
        self.config = config
        self._cv = threading.Condition()  # guards this stage's state and its link's
        self._cmd_lock = threading.RLock()  # one command in flight
        self._link: GrblLink | None = None
        self._limits = config.limits
        self._settings: dict[int, float] = {}
        self._warnings: list[str] = []
        self._connected: Connected | None = None
        self._lock_reason: str | None = None
        self._unlock_note: str | None = None  # what unlock() warns of (a position that may be lost)
        self._fault: str | None = None  # no usable port: a reconnect failed
        self._last_mm: np.ndarray | None = None  # the latest position, kept across a lost port
        self._moving = self._homing = self._closed = False
        self._stop_seq = self._cancel_seq = self._stopping = 0
        self._jog_seq: int | None = None  # status_seq when a non-blocking jog was accepted
        self._open_link()

    # ----------------------------------------------------------------- connection
    def _open_link(self) -> None:
        cfg = self.config
        link = GrblLink(cfg.port, cfg.baud, write_timeout_s=cfg.command_timeout_s, cv=self._cv,
                        on_message=self._on_message)
        try:
            connected = handshake(link, connect_timeout_s=cfg.connect_timeout_s, boot_wait_s=cfg.boot_wait_s,
                                  command_timeout_s=cfg.command_timeout_s, baud=cfg.baud)
            with self._cv:
                settings = dict(link.settings)
            limits = self._machine_limits(settings)
        except BaseException:
            link.close()
            raise
        warnings = gp.rate_warnings(settings, cfg.feed_mm_min)
        for text in warnings:
            log.warning("GRBL %s: %s", cfg.port, text)
        if settings.get(20, 0) == 0:
            log.info("GRBL soft limits are off ($20=0); only the client-side limits protect the travel")
        with self._cv:
            self._link, self._settings, self._limits, self._warnings = link, settings, limits, warnings
            self._connected, self._fault, self._jog_seq = connected, None, None
            self._last_mm = link.position_mm()
            if connected.orphan:
                self._add_lock(connected.orphan)
            if connected.status.state == "Alarm":
                reason, note = self._alarm_at_connect(link, connected)
                self._add_lock(reason)
                self._unlock_note = note

    def _alarm_at_connect(self, link: GrblLink, connected: Connected) -> tuple[str, str | None]:
        """Why a machine is in Alarm as this connection opens, as far as GRBL tells (cv held)."""
        if link.alarm is not None:
            return f"ALARM:{link.alarm}: {gp.alarm_text(link.alarm)}", gp.unlock_note(link.alarm)
        if connected.rebooted and self._settings.get(22, 0) == 1:
            return ("homing lock: GRBL starts in alarm after power-up when homing is enabled ($22=1); home(), or "
                    "unlock() to move without homing", "unlocked without homing: positions count from where the "
                    "machine was at power-up; home() when you can")
        return ("GRBL was already in alarm when this connection opened (an earlier alarm: GRBL keeps the alarm "
                "across resets but does not report its code again); home(), or unlock() if the position is known",
                "unlocked after an earlier alarm whose cause is unknown here: the position may be off; home() "
                "when you can")

    def _machine_limits(self, s: dict[int, float]) -> Limits:
        cfg = self.config
        travel = [s.get(130 + i) for i in range(3)]
        limits = cfg.limits
        if limits is None:
            if any(t is None or t <= 0 for t in travel):
                raise ConfigError("the machine did not report $130-$132 (max travel); set [stage.limits] in rig.toml")
            # GRBL's machine space after homing is negative: [-max travel, 0] on each axis.
            limits = Limits((-travel[0], 0.0), (-travel[1], 0.0), (-travel[2], 0.0))
        for i, axis in enumerate("xyz"):
            lo, hi = getattr(limits, f"{axis}_mm")
            # A box wider than the machine can travel is a wrong number in rig.toml (or on the board).
            if travel[i] is not None and travel[i] > 0 and hi - lo > travel[i] + 1e-6:
                raise ConfigError(
                    f"stage.limits.{axis}_mm [{lo:g}, {hi:g}] spans {hi - lo:g} mm, more than the machine's "
                    f"max travel ${130 + i}={travel[i]:g} mm reported by the board on {cfg.port}; narrow "
                    f"[stage.limits] (or correct ${130 + i} on the board if the machine really travels further)"
                )
        if cfg.start_mm is not None and not limits.contains(cfg.start_mm):
            raise ConfigError(f"stage.start_mm {cfg.start_mm} lies outside the travel limits {limits}")
        return limits

    def _on_message(self, link: GrblLink, msg: gp.Message) -> None:
        """Every line GRBL sends, from the reader thread with ``cv`` held: the lock reasons."""
        if link is not self._link:
            return  # a connection being opened (its handshake decides) or one already replaced
        if msg.kind == "alarm":
            self._add_lock(f"ALARM:{msg.code}: {gp.alarm_text(msg.code)}")
            self._unlock_note = gp.unlock_note(msg.code) or self._unlock_note
        elif msg.kind == "banner" and self._moving and not self._stopping and not self._lock_reason:
            self._add_lock("GRBL was reset during a move (its reset button, or a power dip)")
            self._unlock_note = "GRBL was reset during a move: the position may be lost; home() when you can"
        elif msg.kind == "msg" and "to unlock" in msg.value and not self._lock_reason:
            self._add_lock("GRBL came out of a reset in alarm; unlock() or home()")
        elif msg.kind == "status":
            pos = link.position_mm()
            if pos is not None:
                self._last_mm = pos
            if msg.status.state == "Alarm" and not self._lock_reason:
                self._add_lock("the machine reports Alarm; unlock() or home()")

    def _add_lock(self, reason: str) -> None:
        if not self._lock_reason:
            self._lock_reason = reason
        elif reason not in self._lock_reason:
            self._lock_reason = f"{self._lock_reason}; then {reason}"

    def reconnect(self) -> None:
        """Reopen the port after it vanished (USB unplugged); the stage comes back locked or idle.

        Raises:
            DeviceNotConnectedError: the port is still not usable. The stage stays in ``fault``
                with its last known position; call again once the port is back.
        """
        with self._cmd_lock:
            with self._cv:
                old, self._link = self._link, None
            if old is not None:
                old.close()
            try:
                self._open_link()
            except TactileStudioError as exc:
                with self._cv:
                    self._fault = (f"the GRBL port {self.config.port} is still not usable ({exc}); plug it back in "
                                   "or power the board, then unlock() again")
                    self._cv.notify_all()
                raise DeviceNotConnectedError(self._fault) from exc

    # ----------------------------------------------------------------- state
    def _fault_text(self) -> str | None:
        """Why there is no usable port, or None (cv held)."""
        if self._closed:
            return f"the GRBL stage on {self.config.port} is closed"
        if self._fault or self._link is None:
            return self._fault or f"the GRBL port {self.config.port} is not open"
        return self._link.fault

    def _live_link(self) -> GrblLink:
        with self._cv:
            fault, link = self._fault_text(), self._link
        if fault:
            raise DeviceNotConnectedError(fault)
        return link

    def _position_now(self) -> np.ndarray:
        """(3,) mm: the link's latest report, else the last known one (cv held)."""
        pos = self._link.position_mm() if self._link is not None else None
        if pos is None:
            pos = self._last_mm
        return np.full(3, np.nan) if pos is None else np.array(pos, dtype=float)

    def _refresh_status(self) -> None:
        """Ask for a status report when the latest is older than one poll (never while homing or halted)."""
        with self._cv:
            link = self._link
            usable = self._fault_text() is None and not self._homing and not link.critical
            stale = usable and time.monotonic() - link.status_time > self.config.poll_interval_s
        if stale:
            try:
                link.query_status(self.config.command_timeout_s)
            except TactileStudioError as exc:
                log.debug("status refresh failed: %s", exc)

    @property
    def position_mm(self) -> np.ndarray:
        """(3,) machine position in mm; refreshed when older than one poll; the last known after a lost port."""
        self._refresh_status()
        with self._cv:
            return self._position_now()

    @property
    def limits(self) -> Limits:
        return self._limits

    @property
    def state(self) -> str:
        with self._cv:
            link = self._link
            busy = link is not None and link.status is not None and link.status.state in _BUSY_STATES
        if busy:
            self._refresh_status()  # a jog that ended while nobody polled
        with self._cv:
            link = self._link
            if self._fault_text():
                return "fault"
            if self._lock_reason:
                return "locked"
            jog_unseen = self._jog_seq is not None and link.status_seq <= self._jog_seq
            if self._moving or jog_unseen or (link.status is not None and link.status.state in _BUSY_STATES):
                return "moving"
            return "idle"

    @property
    def lock_reason(self) -> str | None:
        """Why the stage is locked (an alarm's code and meaning, a stop, a reset), None when it is not."""
        with self._cv:
            return self._lock_reason

    @property
    def controller_state(self) -> str | None:
        """GRBL's own state from its latest report (``Idle``, ``Jog``, ``Run``, ``Hold``, ``Alarm``...), or None."""
        with self._cv:
            link = self._link
            return None if link is None or link.status is None else link.status.state

    @property
    def start_mm(self) -> tuple[float, float, float] | None:
        """The configured start pose above the object, or None."""
        return self.config.start_mm

    def info(self) -> dict[str, str]:
        """Human-readable facts for ``tactile-studio stage status``."""
        self._refresh_status()
        with self._cv:
            s, link = self._settings, self._link
            status = link.status if link is not None else None
            out = {
                "firmware": self._connected.banner.text if self._connected else "?",
                "port": self.config.port,
                "connect": self._connected.how if self._connected else "?",
                "machine state": label(status) if status else "?",
                "soft limits ($20)": str(int(s.get(20, 0))),
                "hard limits ($21)": str(int(s.get(21, 0))),
                "homing ($22)": str(int(s.get(22, 0))),
                "max rate ($110-$112, mm/min)": ", ".join(f"{s.get(110 + i, float('nan')):g}" for i in range(3)),
                "accel ($120-$122, mm/s^2)": ", ".join(f"{s.get(120 + i, float('nan')):g}" for i in range(3)),
                "max travel ($130-$132, mm)": ", ".join(f"{s.get(130 + i, float('nan')):g}" for i in range(3)),
            }
            outside = self._outside_text(self._position_now())
            if outside:
                out["position check"] = outside
            if self._lock_reason:
                out["locked because"] = self._lock_reason
            fault = self._fault_text()
            if fault:
                out["fault"] = fault
            for i, text in enumerate(self._warnings):
                out[f"warning {i + 1}"] = text
            return out

    def _outside_text(self, pos: np.ndarray) -> str | None:
        """Which axes of ``pos`` lie outside the travel box, in words; None when inside."""
        bad = []
        for i, axis in enumerate("xyz"):
            lo, hi = getattr(self._limits, f"{axis}_mm")
            if not lo - 1e-6 <= pos[i] <= hi + 1e-6:
                bad.append(f"{axis} {pos[i]:.3f} not in [{lo:g}, {hi:g}]")
        if not bad:
            return None
        return ("OUTSIDE the travel limits: " + ", ".join(bad) + " mm; only moves back inside are accepted. Was the "
                "machine homed, and are [stage.limits] right?")

    def close(self) -> None:
        """Cancel any jog and release the port (and its lock). Safe to call twice."""
        with self._cv:
            if self._closed:
                return
            link = self._link
            moving = self._moving or (link is not None and link.status is not None
                                      and link.status.state in _BUSY_STATES)
            self._closed = True
        if link is None:
            return
        if moving and link.is_open:
            try:
                link.write(gp.JOG_CANCEL)
            except TactileStudioError:
                pass
        link.close()

    def __enter__(self) -> GrblStage:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"GrblStage({self.config.port!r}, state={self.state!r})"
