"""GrblLink: one open serial connection to a GRBL board, and the reader thread that sorts its lines.

The port is opened for exclusive use (pyserial's ``exclusive=True``: a POSIX ``flock``;
Windows ports are exclusive anyway), so a second program can never share the machine's
bytes: it gets :class:`~tactile_studio.errors.DevicePortBusyError` naming the holder and
how to stop the machine. A link is used once: after a lost port the stage opens a new one.

What GRBL has said on this connection (the latest status report, banner, alarm, settings)
lives here, guarded by the condition variable the stage hands in, so that the stage's own
state and the link's change together.
"""

from __future__ import annotations

import errno
import logging
import os
import threading
import time
from collections.abc import Callable

import numpy as np
import serial

from tactile_studio.errors import (
    DeviceNotConnectedError,
    DevicePortBusyError,
    DeviceTimeoutError,
    StageAlarmError,
    StageCommandError,
    StageLimitError,
)
from tactile_studio.rig import grbl_protocol as gp

log = logging.getLogger(__name__)

STATUS_REASK_S = 0.25  # a status query sends '?' again this often until it is answered (a report lost in transit)


def lock_holders(port: str, locks_path: str = "/proc/locks") -> list[int]:
    """The pids holding a ``flock`` on ``port`` (the lock pyserial's ``exclusive=True`` takes), read
    from ``/proc/locks`` (Linux; [] elsewhere). Only the lock counts: a program that merely has the
    port open (a terminal, a second opener waiting) holds no lock and is not named."""
    try:
        st = os.stat(os.path.realpath(port))
        with open(locks_path) as f:
            lines = f.read().splitlines()
    except OSError:
        return []
    device = (os.major(st.st_dev), os.minor(st.st_dev), st.st_ino)
    pids = []
    for line in lines:
        # "1: FLOCK  ADVISORY  WRITE 15709 00:1b:4 0 EOF"; a waiter's line has "->" after the number
        fields = line.split()
        if len(fields) < 6 or fields[1] == "->" or fields[1] != "FLOCK":
            continue
        try:
            major, minor, inode = fields[5].split(":")
            where = (int(major, 16), int(minor, 16), int(inode))
            pid = int(fields[4])
        except ValueError:
            continue
        if where == device and pid not in pids:
            pids.append(pid)
    return pids


def port_holders(port: str) -> list[str]:
    """Who holds ``port``'s lock, as ``pid 1234 (command line)`` (:func:`lock_holders`); [] where unknown.

    Best effort: the command line of another user's process may be unreadable ("?").
    """
    found = []
    for pid in lock_holders(port):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmdline = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            cmdline = "?"
        me = ", this process" if pid == os.getpid() else ""
        found.append(f"pid {pid} ({cmdline[:80]}{me})")
    return found


def busy_message(port: str) -> str:
    """Why a second program may not open ``port``, and how to stop the machine from where it is driven."""
    holders = port_holders(port)
    who = "; ".join(holders) if holders else "another program"
    pids = [h.split()[1] for h in holders]
    ctrl_c = f"Ctrl-C it (kill -INT {' '.join(pids)})" if pids else "Ctrl-C it"
    return (f"the GRBL port {port} is in use by {who}. Only one program drives the machine at a time, so this one "
            f"sent it nothing. To stop the machine now: press STOP in that program (the studio), or {ctrl_c}, "
            "or press the machine's own feed-hold or reset button")


def _open_exclusive(port: str, baud: int, write_timeout_s: float):
    try:
        return serial.serial_for_url(port, baudrate=baud, timeout=0.05, write_timeout=write_timeout_s, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        code = getattr(exc, "errno", None)
        if code in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY) or "exclusively lock" in str(exc):
            raise DevicePortBusyError(busy_message(port)) from exc
        raise DeviceNotConnectedError(
            f"could not open the GRBL port {port!r}: {exc}. Check the USB cable, list ports with "
            "`ls /dev/ttyUSB* /dev/ttyACM*`, and make sure you may use it (group 'dialout')"
        ) from exc


class GrblLink:
    """An open GRBL port, its reader thread, and the request primitives the stage builds on.

    Args:
        port: a serial port or any URL ``serial_for_url`` opens.
        baud: the baud rate.
        write_timeout_s: how long one write may block.
        cv: the condition variable guarding this link's fields (shared with the stage).
        on_message: called by the reader with ``(link, message)`` for every line, ``cv`` held.

    Raises:
        DevicePortBusyError: another program holds the port.
        DeviceNotConnectedError: the port does not open.
    """

    def __init__(self, port: str, baud: int, *, write_timeout_s: float, cv: threading.Condition,
                 on_message: Callable[[GrblLink, gp.Message], None] | None = None):
        self.port, self.cv, self._on_message = port, cv, on_message
        self._write_lock = threading.Lock()
        self._closing = False
        self.response: gp.Message | None = None  # the latest ok / error
        self.status: gp.StatusReport | None = None
        self.status_seq = 0
        self.status_time = 0.0  # time.monotonic() of the latest report
        self.raw_pos: np.ndarray | None = None  # machine position in reported units (mm, or inches when $13=1)
        self.wco: np.ndarray | None = None
        self.banner: gp.Banner | None = None
        self.banner_seq = 0
        self.alarm: int | None = None  # the latest ALARM:N
        self.alarm_seq = 0
        self.critical = False  # a critical alarm since the latest banner: GRBL hears only a soft reset
        self.settings: dict[int, float] = {}
        self.feedback: list[str] = []  # the latest [VER:...], [OPT:...] and similar lines
        self.garbage: list[str] = []
        self.fault: str | None = None
        self._serial = _open_exclusive(port, baud, write_timeout_s)
        self._reader = threading.Thread(target=self._read_loop, args=(self._serial,), name=f"grbl-reader {port}",
                                        daemon=True)
        self._reader.start()

    @property
    def is_open(self) -> bool:
        return self._serial is not None and self.fault is None

    # ----------------------------------------------------------------- reading
    def _read_loop(self, ser) -> None:
        buf = b""
        while not self._closing and ser is self._serial:
            try:
                data = ser.read(ser.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                if not self._closing and ser is self._serial:
                    self._set_fault(f"the GRBL port {self.port} was lost ({exc}); reconnect with unlock()")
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
        with self.cv:
            if msg.kind in ("ok", "error"):
                self.response = msg
            elif msg.kind == "status":
                self._on_status(msg.status)
            elif msg.kind == "alarm":
                self.alarm, self.alarm_seq = msg.code, self.alarm_seq + 1
                self.critical = self.critical or msg.code in gp.ALARM_CRITICAL
                log.error("GRBL %s: ALARM:%s: %s", self.port, msg.code, gp.alarm_text(msg.code))
            elif msg.kind == "banner":
                self.banner, self.banner_seq = msg.banner, self.banner_seq + 1
                self.wco, self.critical = None, False
            elif msg.kind == "setting":
                try:
                    self.settings[msg.code] = float(msg.value)
                except ValueError:
                    pass
            elif msg.kind == "msg":
                log.info("GRBL says: %s", msg.value)
                if msg.value == gp.MSG_RESET_TO_CONTINUE:
                    self.critical = True
            elif msg.kind == "feedback":
                self.feedback = [*self.feedback[-19:], msg.value]
            elif msg.kind == "unknown":
                if len(self.garbage) < 20:
                    self.garbage.append(text[:80])
                log.warning("unexpected line from GRBL: %r", text[:80])
            if self._on_message is not None:
                self._on_message(self, msg)
            self.cv.notify_all()

    def _on_status(self, status: gp.StatusReport) -> None:
        if status.wco is not None:
            self.wco = np.array(status.wco)
        if status.mpos is not None:
            self.raw_pos = np.array(status.mpos)
        elif self.wco is not None:
            self.raw_pos = np.array(status.wpos) + self.wco
        self.status, self.status_seq, self.status_time = status, self.status_seq + 1, time.monotonic()

    def _set_fault(self, reason: str) -> None:
        with self.cv:
            if self.fault is None:
                log.error(reason)
                self.fault = reason
            self.cv.notify_all()

    def position_mm(self) -> np.ndarray | None:
        """(3,) machine position in mm from the latest report, or None before the first. Call with ``cv`` held."""
        if self.raw_pos is None:
            return None
        return self.raw_pos * (gp.INCH_MM if self.settings.get(13, 0) == 1 else 1.0)

    # ----------------------------------------------------------------- requests
    def wait(self, predicate, timeout_s: float, what: str):
        """Block until ``predicate()`` (called with ``cv`` held) is truthy; return its value."""
        deadline = time.monotonic() + timeout_s
        with self.cv:
            while True:
                if self.fault:
                    raise DeviceNotConnectedError(self.fault)
                result = predicate()
                if result:
                    return result
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceTimeoutError(f"GRBL on {self.port}: no {what} within {timeout_s:g} s")
                self.cv.wait(min(left, 0.05))

    def wait_banner(self, seq0: int, timeout_s: float) -> gp.Banner | None:
        """The welcome message after ``banner_seq`` was ``seq0``, or None within ``timeout_s``."""
        try:
            self.wait(lambda: self.banner_seq > seq0, timeout_s, "banner")
        except DeviceTimeoutError:
            return None
        return self.banner

    def write(self, data: bytes) -> None:
        with self._write_lock:
            ser = self._serial
            if ser is None or self.fault:
                raise DeviceNotConnectedError(self.fault or f"the GRBL port {self.port} is closed")
            try:
                ser.write(data)
            except (serial.SerialException, OSError) as exc:
                self._set_fault(f"writing to the GRBL port {self.port} failed ({exc}); reconnect with unlock()")
                raise DeviceNotConnectedError(self.fault) from exc

    def command(self, line: str, timeout_s: float) -> gp.Message:
        """Send one line and wait for its ``ok``; an ``error:N`` raises with its documented meaning."""
        with self.cv:
            self.response = None
            banner0, alarm0 = self.banner_seq, self.alarm_seq
        self.write(line.encode("ascii") + b"\n")

        def answered():  # an alarm or a reset first: after ALARM:9, $H's 'ok' means nothing
            if self.banner_seq != banner0 or self.alarm_seq != alarm0:
                return "interrupted"
            return self.response

        msg = self.wait(answered, timeout_s, f"answer to {line!r}")
        if msg == "interrupted":
            if self.alarm_seq != alarm0:
                raise StageAlarmError(f"GRBL raised ALARM:{self.alarm} during {line!r}: {gp.alarm_text(self.alarm)}")
            raise StageAlarmError(f"GRBL was reset during {line!r}")
        if msg.kind == "error":
            text = f"GRBL refused {line!r}: error:{msg.code} ({gp.error_text(msg.code)})"
            if msg.code == 15:
                raise StageLimitError(text + "; nothing moved")
            if msg.code == 9:
                raise StageAlarmError(text + "; unlock() first")
            raise StageCommandError(text)
        return msg

    def query_status(self, timeout_s: float) -> gp.StatusReport:
        """A fresh status report; ``?`` is sent again every STATUS_REASK_S until one comes.

        Raises:
            StageAlarmError: GRBL is halted in a critical alarm and answers nothing until a reset.
            DeviceTimeoutError: no report within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        with self.cv:
            seq0 = self.status_seq
        asks = 0
        while True:
            with self.cv:
                if self.critical:
                    raise StageAlarmError(f"GRBL is halted in ALARM:{self.alarm} ({gp.alarm_text(self.alarm)}) "
                                          "and answers nothing until a reset; unlock() resets it first")
            self.write(gp.STATUS_QUERY)
            asks += 1
            left = deadline - time.monotonic()
            try:
                self.wait(lambda: self.status_seq > seq0 or self.critical, max(0.0, min(STATUS_REASK_S, left)),
                          "status report")
            except DeviceTimeoutError:
                if time.monotonic() >= deadline:
                    raise DeviceTimeoutError(f"GRBL on {self.port}: no status report within {timeout_s:g} s "
                                             f"(asked {asks} times)") from None
                log.info("GRBL %s: no status report within %.2f s; asking again", self.port, STATUS_REASK_S)
                continue
            with self.cv:
                if self.status_seq > seq0:
                    return self.status

    def pause(self, seconds: float) -> None:
        """Sleep up to ``seconds``, waking early (and raising) when the port is lost."""
        with self.cv:
            self.cv.wait_for(lambda: self.fault is not None, seconds)
            if self.fault:
                raise DeviceNotConnectedError(self.fault)

    def close(self) -> None:
        """Release the port (and its lock). Safe to call twice."""
        self._closing = True
        ser, self._serial = self._serial, None
        cancel = getattr(ser, "cancel_read", None)  # wake the reader now, not at its next 50 ms read timeout
        if callable(cancel):
            try:
                cancel()
            except (serial.SerialException, OSError, NotImplementedError):
                pass
        if self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass
