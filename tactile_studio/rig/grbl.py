"""GrblStage: a 3-axis CNC stage running GRBL 1.1 (or GrblHAL, FluidNC), over pyserial.

One reader thread sorts everything GRBL sends (see :mod:`tactile_studio.rig.grbl_protocol`);
callers send one command at a time and wait, always with a timeout. Moves are ``$J=`` jogs
followed by ``?`` polling until the machine is ``Idle`` again; a continuous jog
(:meth:`GrblStage.jog_watched`, the studio's hold-to-jog) is one ``$J=`` toward a target,
ended by the jog-cancel byte 0x85. No target outside the configured travel box is ever
written to the port.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import serial

from tactile_studio.errors import (
    ConfigError,
    DeviceNotConnectedError,
    DeviceProtocolError,
    DeviceTimeoutError,
    StageAlarmError,
    StageCommandError,
    StageLimitError,
    TactileStudioError,
)
from tactile_studio.rig import grbl_protocol as gp
from tactile_studio.rig.base import Limits, finite_vector, jog_feed

log = logging.getLogger(__name__)

_BUSY_STATES = ("Run", "Jog", "Home")
_INTERRUPTED_STATES = ("Hold", "Door", "Sleep", "Check")
JOG_CHECK_S = 0.02  # a continuous jog calls its stop_when() this often (a release stops it within ~this)
MAX_JOG_LINES_PER_S = 50.0  # a checked jog sends its $J= segments no faster than this (segments of >= 20 ms)
FED_JOG_POLL_S = 0.05  # a checked jog asks for the status at least this often (GRBL answers '?' at once)


def _positive(obj, name: str) -> None:
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"GrblConfig.{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class GrblConfig:
    """How to reach and drive a GRBL stage. Only ``port`` is required."""

    port: str  # /dev/ttyUSB0, COM3, socket://host:23, rfc2217://host:port: anything serial_for_url opens
    baud: int = 115200  # GRBL 1.1's default
    feed_mm_min: float = 1000.0  # jog feed; GRBL caps it at the $110-$112 max rates
    limits: Limits | None = None  # client-side travel box; None: the machine's own (-$13x, 0)
    start_mm: tuple[float, float, float] | None = None  # start pose above the object, for jobs
    connect_timeout_s: float = 5.0  # banner, status and $$ after opening the port
    boot_wait_s: float = 2.0  # Arduino boards reboot when the port opens; wait this long before a soft reset
    command_timeout_s: float = 2.0  # answer (ok/error) to one line, or one status report
    motion_margin_s: float = 5.0  # added to the planned duration of a move before giving up
    homing_timeout_s: float = 120.0  # $H searches up to 1.5 x max travel per axis
    poll_interval_s: float = 0.1  # status polling while moving (GRBL suggests 5-10 Hz at most)
    stop_timeout_s: float = 2.0  # feed hold deceleration, then the banner after the soft reset
    position_tolerance_mm: float = 0.01  # arrival check; GRBL reports 0.001 mm

    def __post_init__(self) -> None:
        if not isinstance(self.port, str) or not self.port.strip():
            raise ConfigError(f"GrblConfig.port must name a serial port or URL such as /dev/ttyUSB0, got {self.port!r}")
        if isinstance(self.baud, bool) or not isinstance(self.baud, int) or self.baud <= 0:
            raise ConfigError(f"GrblConfig.baud must be a positive integer such as 115200, got {self.baud!r}")
        for name in ("feed_mm_min", "connect_timeout_s", "command_timeout_s", "motion_margin_s",
                     "homing_timeout_s", "poll_interval_s", "stop_timeout_s", "position_tolerance_mm"):
            _positive(self, name)
        if isinstance(self.boot_wait_s, bool) or not isinstance(self.boot_wait_s, (int, float)) or not (
            0 <= self.boot_wait_s < math.inf
        ):
            raise ConfigError(f"GrblConfig.boot_wait_s must be a number >= 0, got {self.boot_wait_s!r}")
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


class GrblStage:
    """A GRBL 1.1 stage implementing :class:`tactile_studio.rig.base.Stage`.

    Opening connects: it waits for the banner (soft-resetting the board if it stays quiet),
    reads the status and ``$$``, and warns when the machine is too slow for the paper's
    1.5 Hz loop. Nothing moves on connect.

    Args:
        config: the port, feed, limits and timeouts.
    """

    def __init__(self, config: GrblConfig):
        self.config = config
        self._cv = threading.Condition()
        self._write_lock = threading.Lock()
        self._cmd_lock = threading.RLock()  # one command in flight
        self._serial = None
        self._reader: threading.Thread | None = None
        self._closing = False
        self._limits = config.limits
        self._settings: dict[int, float] = {}
        self._reset_state()
        self._connect()

    # ----------------------------------------------------------------- connection
    def _reset_state(self) -> None:
        self._response: gp.Message | None = None
        self._status: gp.StatusReport | None = None
        self._status_seq = 0
        self._status_time = 0.0
        self._raw_pos: np.ndarray | None = None  # reported units (mm, or inches when $13=1)
        self._wco: np.ndarray | None = None
        self._banner: gp.Banner | None = None
        self._banner_seq = 0
        self._alarm_seq = 0
        self._lock_reason: str | None = None
        self._fault: str | None = None
        self._moving = False
        self._homing = False
        self._stop_seq = 0
        self._cancel_seq = 0
        self._garbage: list[str] = []
        self._warnings: list[str] = []

    def _connect(self) -> None:
        cfg = self.config
        try:
            ser = serial.serial_for_url(cfg.port, baudrate=cfg.baud, timeout=0.05, write_timeout=cfg.command_timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceNotConnectedError(
                f"could not open the GRBL port {cfg.port!r}: {exc}. Check the USB cable, list ports with "
                "`ls /dev/ttyUSB* /dev/ttyACM*`, and make sure you may use it (group 'dialout')"
            ) from exc
        self._serial = ser
        self._reader = threading.Thread(target=self._read_loop, args=(ser,), name=f"grbl-reader {cfg.port}", daemon=True)
        self._reader.start()
        try:
            self._handshake()
        except BaseException:
            self._close_port()
            raise

    def _handshake(self) -> None:
        cfg = self.config
        deadline = time.monotonic() + cfg.connect_timeout_s
        banner = self._wait_banner(0, cfg.boot_wait_s)
        if banner is None:
            self._write(gp.SOFT_RESET)
            banner = self._wait_banner(0, max(0.0, deadline - time.monotonic()))
        if banner is None:
            with self._cv:
                garbage = list(self._garbage[:3])
            if garbage:
                raise DeviceProtocolError(
                    f"{cfg.port} answered, but not as GRBL (no 'Grbl 1.1' banner); first lines: {garbage!r}. "
                    f"Is the baud rate ({cfg.baud}) right, and is this the CNC board?"
                )
            raise DeviceTimeoutError(
                f"no answer from {cfg.port} within {cfg.connect_timeout_s:g} s: is it a GRBL board and is it powered?"
            )
        if not banner.supports_jogging:
            raise DeviceProtocolError(f"{cfg.port} runs {banner.text!r}; jogging needs GRBL 1.1 or newer")
        log.info("connected to %s on %s", banner.text, cfg.port)
        time.sleep(0.05)  # the unlock reminder, if any, follows the banner
        self._query_status(cfg.command_timeout_s)
        self._command("$$", cfg.command_timeout_s)
        self._check_settings()
        if self._raw_pos is None:
            self._query_status(cfg.command_timeout_s)
        if self._raw_pos is None:
            raise DeviceProtocolError("GRBL reports work positions without an offset (WCO); set $10=1 for MPos")

    def _check_settings(self) -> None:
        s, cfg = self._settings, self.config
        travel = [s.get(130 + i) for i in range(3)]
        if self._limits is None:
            if any(t is None or t <= 0 for t in travel):
                raise ConfigError(
                    "the machine did not report $130-$132 (max travel); set [stage.limits] in rig.toml"
                )
            # GRBL's machine space after homing is negative: [-max travel, 0] on each axis.
            self._limits = Limits((-travel[0], 0.0), (-travel[1], 0.0), (-travel[2], 0.0))
        for i, axis in enumerate("xyz"):
            lo, hi = getattr(self._limits, f"{axis}_mm")
            # A box wider than the machine can travel is a wrong number in rig.toml (or on the board).
            if travel[i] is not None and travel[i] > 0 and hi - lo > travel[i] + 1e-6:
                raise ConfigError(
                    f"stage.limits.{axis}_mm [{lo:g}, {hi:g}] spans {hi - lo:g} mm, more than the machine's "
                    f"max travel ${130 + i}={travel[i]:g} mm reported by the board on {cfg.port}; narrow "
                    f"[stage.limits] (or correct ${130 + i} on the board if the machine really travels further)"
                )
        if cfg.start_mm is not None and not self._limits.contains(cfg.start_mm):
            raise ConfigError(f"stage.start_mm {cfg.start_mm} lies outside the travel limits {self._limits}")
        self._warnings = gp.rate_warnings(s, cfg.feed_mm_min)
        for text in self._warnings:
            log.warning("GRBL %s: %s", cfg.port, text)
        if s.get(20, 0) == 0:
            log.info("GRBL soft limits are off ($20=0); only the client-side limits protect the travel")

    def _read_loop(self, ser) -> None:
        buf = b""
        while not self._closing and ser is self._serial:
            try:
                data = ser.read(ser.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                if not self._closing and ser is self._serial:
                    self._set_fault(f"the GRBL port {self.config.port} was lost ({exc}); reconnect with unlock()")
                return
            if not data:
                continue
            buf += data
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                self._handle(raw.decode("ascii", errors="replace").strip("\r "))
            if len(buf) > 512:  # no line ending in sight: noise or a wrong baud rate
                self._handle(buf.decode("ascii", errors="replace"))
                buf = b""

    def _handle(self, text: str) -> None:
        msg = gp.parse_line(text)
        with self._cv:
            if msg.kind in ("ok", "error"):
                self._response = msg
            elif msg.kind == "status":
                self._on_status(msg.status)
            elif msg.kind == "alarm":
                self._alarm_seq += 1
                self._lock_reason = f"ALARM:{msg.code}: {gp.alarm_text(msg.code)}"
                log.error("GRBL %s", self._lock_reason)
            elif msg.kind == "banner":
                self._banner = msg.banner
                self._banner_seq += 1
                self._wco = None
                if self._moving:  # stop() has set its own reason already
                    self._lock_reason = self._lock_reason or "GRBL reset itself during a move"
            elif msg.kind == "setting":
                try:
                    self._settings[msg.code] = float(msg.value)
                except ValueError:
                    pass
            elif msg.kind == "msg":
                log.info("GRBL says: %s", msg.value)
                if "to unlock" in msg.value and not self._lock_reason:
                    self._lock_reason = "the machine starts in alarm (homing lock): run home(), or unlock()"
            elif msg.kind == "unknown":
                if len(self._garbage) < 20:
                    self._garbage.append(text[:80])
                log.warning("unexpected line from GRBL: %r", text[:80])
            self._cv.notify_all()

    def _on_status(self, status: gp.StatusReport) -> None:
        if status.wco is not None:
            self._wco = np.array(status.wco)
        if status.mpos is not None:
            self._raw_pos = np.array(status.mpos)
        elif self._wco is not None:
            self._raw_pos = np.array(status.wpos) + self._wco
        self._status = status
        self._status_seq += 1
        self._status_time = time.monotonic()
        if status.state == "Alarm" and not self._lock_reason:
            self._lock_reason = "the machine reports Alarm; unlock() or home()"

    def _set_fault(self, reason: str) -> None:
        with self._cv:
            if self._fault is None:
                log.error(reason)
                self._fault = reason
            self._cv.notify_all()

    def _close_port(self) -> None:
        ser, self._serial = self._serial, None
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

    def reconnect(self) -> None:
        """Reopen the port after it vanished (USB unplugged); the stage comes back locked or idle."""
        with self._cmd_lock:
            self._close_port()
            self._reset_state()
            self._connect()

    # ----------------------------------------------------------------- low level
    def _wait(self, predicate, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                if self._fault:
                    raise DeviceNotConnectedError(self._fault)
                result = predicate()
                if result:
                    return result
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceTimeoutError(f"GRBL on {self.config.port}: no {what} within {timeout_s:g} s")
                self._cv.wait(min(left, 0.05))

    def _wait_banner(self, seq0: int, timeout_s: float) -> gp.Banner | None:
        try:
            self._wait(lambda: self._banner_seq > seq0, timeout_s, "banner")
        except DeviceTimeoutError:
            return None
        return self._banner

    def _write(self, data: bytes) -> None:
        with self._write_lock:
            ser = self._serial
            if ser is None or self._fault:
                raise DeviceNotConnectedError(self._fault or f"the GRBL port {self.config.port} is closed")
            try:
                ser.write(data)
            except (serial.SerialException, OSError) as exc:
                self._set_fault(f"writing to the GRBL port {self.config.port} failed ({exc})")
                raise DeviceNotConnectedError(self._fault) from exc

    def _command(self, line: str, timeout_s: float) -> gp.Message:
        with self._cmd_lock:
            with self._cv:
                self._response = None
                banner0, alarm0 = self._banner_seq, self._alarm_seq
            self._write(line.encode("ascii") + b"\n")

            def answered():
                if self._response is not None:
                    return self._response
                if self._banner_seq != banner0 or self._alarm_seq != alarm0:
                    return "interrupted"
                return None

            msg = self._wait(answered, timeout_s, f"answer to {line!r}")
            if msg == "interrupted":
                raise StageAlarmError(f"GRBL was reset or raised an alarm during {line!r}: {self._lock_reason}")
            if msg.kind == "error":
                text = f"GRBL refused {line!r}: error:{msg.code} ({gp.error_text(msg.code)})"
                if msg.code == 15:
                    raise StageLimitError(text + "; nothing moved")
                if msg.code == 9:
                    raise StageAlarmError(text + "; unlock() first")
                raise StageCommandError(text)
            return msg

    def _query_status(self, timeout_s: float) -> gp.StatusReport:
        with self._cv:
            seq0 = self._status_seq
        self._write(gp.STATUS_QUERY)
        self._wait(lambda: self._status_seq > seq0, timeout_s, "status report")
        return self._status

    def _position_now(self) -> np.ndarray:
        if self._raw_pos is None:
            return np.full(3, np.nan)
        scale = gp.INCH_MM if self._settings.get(13, 0) == 1 else 1.0
        return self._raw_pos * scale

    # ----------------------------------------------------------------- Stage protocol
    @property
    def position_mm(self) -> np.ndarray:
        """(3,) machine position in mm; refreshed with a status query when older than one poll."""
        with self._cv:
            stale = time.monotonic() - self._status_time > self.config.poll_interval_s
            can_query = not (self._fault or self._homing or self._closing)
        if stale and can_query:
            try:
                self._query_status(self.config.command_timeout_s)
            except TactileStudioError as exc:
                log.debug("status refresh failed: %s", exc)
        with self._cv:
            return self._position_now().copy()

    @property
    def limits(self) -> Limits:
        return self._limits

    @property
    def state(self) -> str:
        with self._cv:
            if self._fault:
                return "fault"
            if self._lock_reason:
                return "locked"
            if self._moving or (self._status is not None and self._status.state in _BUSY_STATES):
                return "moving"
            return "idle"

    @property
    def start_mm(self) -> tuple[float, float, float] | None:
        """The configured start pose above the object, or None."""
        return self.config.start_mm

    def info(self) -> dict[str, str]:
        """Human-readable facts for ``tactile-studio stage status``."""
        with self._cv:
            s = self._settings
            out = {
                "firmware": self._banner.text if self._banner else "?",
                "port": self.config.port,
                "machine state": self._status.state if self._status else "?",
                "soft limits ($20)": str(int(s.get(20, 0))),
                "hard limits ($21)": str(int(s.get(21, 0))),
                "homing ($22)": str(int(s.get(22, 0))),
                "max rate ($110-$112, mm/min)": ", ".join(f"{s.get(110 + i, float('nan')):g}" for i in range(3)),
                "accel ($120-$122, mm/s^2)": ", ".join(f"{s.get(120 + i, float('nan')):g}" for i in range(3)),
                "max travel ($130-$132, mm)": ", ".join(f"{s.get(130 + i, float('nan')):g}" for i in range(3)),
            }
            if self._lock_reason:
                out["locked because"] = self._lock_reason
            if self._fault:
                out["fault"] = self._fault
            for i, text in enumerate(self._warnings):
                out[f"warning {i + 1}"] = text
            return out

    def _check_can_move(self) -> None:
        with self._cv:
            if self._fault:
                raise DeviceNotConnectedError(self._fault)
            if self._lock_reason:
                raise StageAlarmError(f"the stage is locked ({self._lock_reason}); call unlock() first. Nothing moved")

    def _idle_position(self) -> np.ndarray:
        status = self._query_status(self.config.command_timeout_s)
        self._check_can_move()
        if status.state != "Idle":
            raise StageCommandError(f"the machine is {status.state}, not Idle; wait, or cancel_jog(). Nothing moved")
        with self._cv:
            return self._position_now().copy()

    def _send_jog(self, delta_or_target, *, relative: bool) -> tuple[np.ndarray, np.ndarray] | None:
        """Check and send one jog; returns (start, target) or None for a null move."""
        values = finite_vector(delta_or_target, "move" if relative else "target")
        values = np.array(gp.round_mm(values))
        self._check_can_move()
        start = self._idle_position()
        target = self._limits.check(start + values if relative else values)
        if np.max(np.abs(target - start)) < 5e-4:
            return None
        words = values if relative else target
        self._command(gp.jog_command(words, feed_mm_min=self.config.feed_mm_min, relative=relative),
                      self.config.command_timeout_s)
        return start, target

    def _move(self, values, *, relative: bool) -> None:
        with self._cmd_lock:
            with self._cv:
                stop0, cancel0 = self._stop_seq, self._cancel_seq
                self._moving = True
            try:
                sent = self._send_jog(values, relative=relative)
                if sent is not None:
                    self._wait_until_idle(*sent, stop0=stop0, cancel0=cancel0)
            finally:
                with self._cv:
                    self._moving = False

    def _wait_until_idle(self, start, target, *, stop0: int, cancel0: int) -> None:
        cfg = self.config
        timeout_s = 1.5 * gp.move_time_s(target - start, feed_mm_min=cfg.feed_mm_min, settings=self._settings)
        deadline = time.monotonic() + timeout_s + cfg.motion_margin_s
        while True:
            try:
                status = self._query_status(cfg.command_timeout_s)
            except DeviceTimeoutError:
                if self._stop_seq == stop0:
                    raise
                status = None
            with self._cv:
                if self._stop_seq != stop0:
                    raise StageAlarmError(f"the move was stopped by stop() and the stage is locked: {self._lock_reason}")
                if self._lock_reason:
                    raise StageAlarmError(f"the move ended in an alarm: {self._lock_reason}")
                state = status.state
                if state == "Idle":
                    pos = self._position_now()
                    if self._cancel_seq == cancel0 and np.max(np.abs(pos - target)) > cfg.position_tolerance_mm:
                        log.warning("GRBL is idle at %s, not at the target %s", pos, target)
                    return
            if state in _INTERRUPTED_STATES:
                self.stop()
                raise StageAlarmError(f"the machine went to {state} during the move; stopped and locked")
            if time.monotonic() > deadline:
                self._write(gp.JOG_CANCEL)
                raise DeviceTimeoutError(f"the move to {target} did not finish in time; jog cancelled")
            with self._cv:
                self._cv.wait_for(lambda: self._stop_seq != stop0 or self._fault, cfg.poll_interval_s)

    def move_by(self, dx: float, dy: float, dz: float) -> None:
        """Jog by (dx, dy, dz) mm (``$J=G91``) and block until idle; StageLimitError before sending if out of bounds."""
        self._move((dx, dy, dz), relative=True)

    def move_to(self, x: float, y: float, z: float) -> None:
        """Jog to (x, y, z) mm in machine coordinates (``$J=G53``) and block until idle."""
        self._move((x, y, z), relative=False)

    def jog(self, dx: float, dy: float, dz: float) -> None:
        """Start a checked relative jog and return at once (for a held UI button); see :meth:`cancel_jog`."""
        with self._cmd_lock:
            self._send_jog((dx, dy, dz), relative=True)

    def cancel_jog(self) -> None:
        """Jog cancel (0x85): decelerate and drop queued jogs; a waiting move_by returns early."""
        with self._cv:
            self._cancel_seq += 1
        self._write(gp.JOG_CANCEL)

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
        Returns False after a cancel, the machine Idle again; True on arrival.
        """
        with self._cmd_lock:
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
                start = self._idle_position()
                if np.max(np.abs(target - start)) < 5e-4:
                    return True
                segment_mm = max(every_mm / 2, feed / 60.0 / MAX_JOG_LINES_PER_S) if math.isfinite(every_mm) else math.inf
                return self._watch_jog(start, target, stop_when=stop_when, feed_mm_min=feed, stop0=stop0,
                                       segment_mm=segment_mm)
            finally:
                with self._cv:
                    self._moving = False

    def _watch_jog(self, start, target, *, stop_when: Callable[[], bool], feed_mm_min: float, stop0: int,
                   segment_mm: float) -> bool:
        cfg = self.config
        path = target - start
        length = float(np.linalg.norm(path))
        n = max(1, math.ceil(length / segment_mm - 1e-9)) if math.isfinite(segment_mm) else 1
        unit = path / length
        speed = feed_mm_min / 60.0  # mm/s
        timeout_s = 1.5 * gp.move_time_s(path, feed_mm_min=feed_mm_min, settings=self._settings) + cfg.motion_margin_s
        # A fed jog polls often: where the machine really is bounds how far ahead segments go.
        poll_s = cfg.poll_interval_s if n == 1 else min(cfg.poll_interval_s, FED_JOG_POLL_S)
        t0 = time.monotonic()  # when the machine would have been at start, at the feed all along
        deadline = t0 + timeout_s
        known_mm, known_t = 0.0, t0  # progress along the path at the latest status report, and when
        sent, next_poll = 0, 0.0
        while True:
            if stop_when():
                if sent:
                    self.cancel_jog()
                    self._wait_idle_after_cancel(stop0)
                return False
            now = time.monotonic()
            # where the machine should be: at the feed since t0, and no further than the feed
            # since the latest report (it may have slowed or waited)
            expected_mm = min((now - t0) * speed, known_mm + (now - known_t) * speed)
            due = n if n == 1 else min(n, int(expected_mm * n / length) + 2)
            while sent < due:  # keep the planner two segments ahead, never more
                sent += 1
                point = target if sent == n else start + path * (sent / n)
                line = gp.jog_command(gp.round_mm(point), feed_mm_min=feed_mm_min, relative=False)
                self._command(line, cfg.command_timeout_s)
            if now >= next_poll:
                next_poll = now + poll_s
                status = self._status_during_jog(stop0)
                with self._cv:
                    if self._stop_seq != stop0:
                        raise StageAlarmError(f"the jog was stopped by stop() and the stage is locked: {self._lock_reason}")
                    if self._lock_reason:
                        raise StageAlarmError(f"the jog ended in an alarm: {self._lock_reason}")
                    known_mm, known_t = float(np.dot(self._position_now() - start, unit)), time.monotonic()
                if status.state == "Idle":
                    if sent == n:
                        return True
                    # this host fell behind and the machine waited at the last segment: go on from there
                    t0, deadline = known_t - known_mm / speed, now + timeout_s
                elif status.state in _INTERRUPTED_STATES:
                    self.stop()
                    raise StageAlarmError(f"the machine went to {status.state} during the jog; stopped and locked")
                if now > deadline:
                    self.cancel_jog()
                    raise DeviceTimeoutError(f"the jog to {target} did not finish in time; jog cancelled")
            with self._cv:
                self._cv.wait_for(lambda: self._stop_seq != stop0 or self._fault, JOG_CHECK_S)
                if self._fault:
                    raise DeviceNotConnectedError(self._fault)
                if self._stop_seq != stop0:
                    raise StageAlarmError(f"the jog was stopped by stop() and the stage is locked: {self._lock_reason}")

    def _status_during_jog(self, stop0: int) -> gp.StatusReport:
        """A status report; a timeout while stop() resets the board is that stop, not a timeout."""
        try:
            return self._query_status(self.config.command_timeout_s)
        except DeviceTimeoutError:
            if self._stop_seq == stop0:
                raise
            raise StageAlarmError(f"the jog was stopped by stop() and the stage is locked: {self._lock_reason}") from None

    def _wait_idle_after_cancel(self, stop0: int) -> None:
        """After 0x85: poll until GRBL has ramped down and reports Idle."""
        cfg = self.config
        deadline = time.monotonic() + cfg.stop_timeout_s + cfg.motion_margin_s
        while True:
            status = self._status_during_jog(stop0)
            with self._cv:
                if self._stop_seq != stop0 or self._lock_reason:
                    raise StageAlarmError(f"the jog was stopped and the stage is locked: {self._lock_reason}")
            if status.state == "Idle":
                return
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(f"GRBL did not come to Idle after a jog cancel (it reports {status.state})")
            time.sleep(min(0.02, cfg.poll_interval_s))

    def stop(self) -> None:
        """Emergency stop: feed hold, soft reset, then locked until :meth:`unlock`. Never raises."""
        cfg = self.config
        with self._cv:
            self._stop_seq += 1
            self._lock_reason = self._lock_reason or "stopped by stop(); call unlock() to move again"
            banner0 = self._banner_seq
            self._cv.notify_all()
        try:
            self._write(gp.FEED_HOLD)
            deadline = time.monotonic() + cfg.stop_timeout_s / 2
            while time.monotonic() < deadline:  # let it decelerate so the reset loses no steps
                status = self._query_status(min(0.2, cfg.command_timeout_s))
                if status.state in ("Idle", "Alarm") or (status.state == "Hold" and status.substate == 0):
                    break
                time.sleep(0.01)
        except TactileStudioError as exc:
            log.warning("feed hold during stop(): %s", exc)
        try:
            self._write(gp.SOFT_RESET)
            if self._wait_banner(banner0, cfg.stop_timeout_s) is None:
                log.error("no banner after the soft reset in stop(); the stage stays locked")
        except TactileStudioError as exc:
            log.error("soft reset during stop() failed: %s", exc)

    def unlock(self) -> None:
        """Clear a stop or alarm (``$X``); after a lost port, reconnect first."""
        if self.state == "fault":
            self.reconnect()
        with self._cmd_lock:
            self._command("$X", self.config.command_timeout_s)
            with self._cv:
                self._lock_reason = None
            status = self._query_status(self.config.command_timeout_s)
            if status.state == "Alarm":
                raise StageAlarmError("GRBL is still in Alarm after $X")
        log.warning("GRBL unlocked: the position may be lost after an alarm; home() when you can")

    def home(self) -> None:
        """Run the homing cycle (``$H``); needs limit switches and ``$22=1``."""
        if self._settings.get(22, 0) == 0:
            raise StageCommandError("homing is disabled on this machine ($22=0); wire the limit switches and set $22=1")
        with self._cmd_lock:
            with self._cv:
                if self._fault:
                    raise DeviceNotConnectedError(self._fault)
                self._homing = self._moving = True
            try:
                self._command("$H", self.config.homing_timeout_s)
            finally:
                with self._cv:
                    self._homing = self._moving = False
            with self._cv:
                self._lock_reason = None
            self._query_status(self.config.command_timeout_s)

    def close(self) -> None:
        """Cancel any jog and release the port. Safe to call twice."""
        if self._serial is None:
            return
        if self.state == "moving":
            try:
                self._write(gp.JOG_CANCEL)
            except TactileStudioError:
                pass
        self._closing = True
        self._close_port()

    def __enter__(self) -> GrblStage:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"GrblStage({self.config.port!r}, state={self.state!r})"
