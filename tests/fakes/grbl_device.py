"""A fake GRBL 1.1 board on a pseudo-terminal, behaving as the GRBL 1.1 documents say.

The driver opens ``FakeGrbl.port`` (a symlink to the pty's slave end) with pyserial, so
its own serial code runs unchanged. The fake thread serves the master end and holds no
slave end itself, so it sees when the driver opens or closes the port (the pty hangs up):

- real-time bytes ``?`` ``!`` ``~`` 0x18 0x85 are picked out of the stream at once;
- lines answer ``ok`` / ``error:N``; ``$$`` and ``$I`` print settings and build info
  (``Idle`` or ``Alarm`` only); ``$X``, ``$H``, ``$J=``, and ``G0``/``G1`` moves (``Run``);
- motions follow a trapezoidal profile from the feed, ``$11x`` max rates and ``$12x``
  accelerations, in real time; a jog queued behind one in the same direction blends into it;
- ``!`` during a jog decelerates at ``$12x`` and cancels it (back to ``Idle``, as 0x85 does);
  during a ``Run`` it decelerates (``Hold:1``), then waits in ``Hold:0`` until ``~``; when
  ``Idle`` it holds at once (``Hold:0``);
- a soft reset while moving (a jog, a run, ``Hold:1``, homing) gives ``ALARM:3`` (``ALARM:6``
  while homing), then the banner; at rest (``Idle``, ``Hold:0``) it keeps the position;
- ``error:15`` for jog targets outside its own soft limits ([-$13x, 0], when ``$20=1``),
  ``ALARM:2`` for a ``G1`` there; ``ALARM:1`` and ``ALARM:2`` are critical: ``[MSG:Reset to
  continue]``, then nothing but a soft reset is heard (no status reports, lines dropped);
- homing failures (``ALARM:8``/``9``) reset the board themselves: alarm, banner, reminder;
- the board either keeps running when the port opens (most USB-serial boards, network
  bridges) or reboots then (``reboot_on_open``: an Arduino's DTR reset), silent while it boots;
- :meth:`unplug` makes the port vanish, :meth:`replug` brings a new one at the same path;
  :meth:`press_feed_hold`, :meth:`press_reset` and :meth:`trigger_alarm` are the machine's
  own buttons and switches; ``drop_reports`` loses the next status reports.
"""

from __future__ import annotations

import math
import os
import re
import select
import threading
import time
import tty

DEFAULT_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0,
    20: 1, 21: 0, 22: 1, 23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0,
    30: 1000, 31: 0, 32: 0, 100: 250.0, 101: 250.0, 102: 250.0,
    110: 12000.0, 111: 12000.0, 112: 6000.0,  # mm/min: fast, so tests run quickly
    120: 2000.0, 121: 2000.0, 122: 2000.0,  # mm/s^2
    130: 200.0, 131: 200.0, 132: 50.0,
}
REALTIME = {ord("?"), ord("!"), ord("~"), 0x18, 0x85}
CRITICAL_ALARMS = (1, 2)  # hard and soft limit: "[MSG:Reset to continue]" (interface.md)
_WORD = re.compile(r"([A-Z])([-+]?[0-9]*\.?[0-9]+)")


class Motion:
    """A straight move from ``p0`` by ``length`` along ``unit`` with a trapezoidal speed profile,
    entered at speed ``v0`` (0 from rest; more where it continues a blended jog)."""

    def __init__(self, p0, unit, length, v0, vmax, accel, t0, *, decel_only=False):
        self.p0, self.unit, self.t0, self.a = list(p0), unit, t0, accel
        self.v0 = v0
        if decel_only:  # feed hold: v0 down to zero
            self.length = v0 * v0 / (2 * accel)
            self.t_acc, self.t_cruise, self.vpeak = 0.0, 0.0, v0
        else:
            # ramp v0 -> vpeak -> 0 within the length: vpeak^2 = (2 a L + v0^2) / 2 when it cannot cruise
            vpeak = max(v0, min(vmax, math.sqrt(accel * length + v0 * v0 / 2)))
            d_ramps = (vpeak * vpeak - v0 * v0) / (2 * accel) + vpeak * vpeak / (2 * accel)
            self.length, self.vpeak = length, vpeak
            self.t_acc = (vpeak - v0) / accel
            self.t_cruise = max(0.0, length - d_ramps) / vpeak if vpeak > 0 else 0.0
        self.duration = self.t_acc + self.t_cruise + self.vpeak / accel

    def s_v(self, t: float) -> tuple[float, float]:
        """Distance travelled (mm) and speed (mm/s) at absolute time ``t``."""
        t = min(max(t - self.t0, 0.0), self.duration)
        a, vp, v0 = self.a, self.vpeak, self.v0
        if t <= self.t_acc:
            return v0 * t + 0.5 * a * t * t, v0 + a * t
        s_acc = v0 * self.t_acc + 0.5 * a * self.t_acc**2
        if t <= self.t_acc + self.t_cruise:
            return s_acc + vp * (t - self.t_acc), vp
        td = t - self.t_acc - self.t_cruise
        return min(self.length, s_acc + vp * self.t_cruise + vp * td - 0.5 * a * td * td), max(0.0, vp - a * td)

    def position(self, t: float) -> list[float]:
        s, _ = self.s_v(t)
        return [p + u * s for p, u in zip(self.p0, self.unit, strict=True)]

    def done(self, t: float) -> bool:
        return t - self.t0 >= self.duration


class FakeGrbl:
    """A GRBL 1.1 board. Use as a context manager; ``port`` is the path to open.

    Args:
        link_path: where to put the symlink to the pty (a tmp_path file).
        settings: overrides of :data:`DEFAULT_SETTINGS`.
        version: the banner's version, e.g. ``"1.1h"`` (``"0.9j"`` to test refusal).
        start_in_alarm: start (and reboot) into Alarm with the unlock reminder, as with homing lock.
        garbage: answer everything with noise and never a banner (a wrong device or baud rate).
        silent: never answer at all.
        wco: the work coordinate offset, reported with ``WPos`` when ``$10=0``.
        homing_time_s: how long ``$H`` takes.
        reboot_on_open: reboot whenever the port is opened (an Arduino's DTR reset), silent
            for ``boot_time_s``, then the banner; otherwise the board keeps running, quiet.
        fail_homing: end every ``$H`` with this homing alarm (8: pull-off, 9: no switch found).
        ignores_stops: a broken board whose feed hold and jog cancel do nothing (only a reset stops it).
    """

    def __init__(self, link_path, *, settings=None, version="1.1h", start_in_alarm=False, garbage=False,
                 silent=False, wco=(0.0, 0.0, 0.0), homing_time_s=0.2, reboot_on_open=False, boot_time_s=0.3,
                 fail_homing=None, ignores_stops=False):
        self.link_path = str(link_path)
        self.settings = dict(DEFAULT_SETTINGS)
        self.settings.update(settings or {})
        self.version, self.garbage, self.silent = version, garbage, silent
        self.wco, self.homing_time_s = tuple(wco), homing_time_s
        self.reboot_on_open, self.boot_time_s, self.fail_homing = reboot_on_open, boot_time_s, fail_homing
        self.start_in_alarm, self.ignores_stops = start_in_alarm, ignores_stops
        self.state = "Alarm" if start_in_alarm else "Idle"
        self.substate: int | None = None
        self.pos = [0.0, 0.0, 0.0]  # machine position, mm
        self.motion: Motion | None = None
        self.motion_feed = 0.0  # mm/min of the running motion
        self.queue: list[tuple[list[float], float]] = []  # queued targets (machine mm) and feeds
        self.held: tuple[list[float], float] | None = None  # a run's target, waiting in Hold for '~'
        self.relative = False  # G90 / G91 for G-code moves
        self.homing_until: float | None = None
        self.booting_until: float | None = None
        self.critical = False  # after ALARM:1/2: deaf to all but a soft reset
        self.cancelling = False  # a jog cancel (or a hold of a jog) is ramping down
        self.drop_reports = 0  # the next this many '?' go unanswered (a lost report)
        self.lines: list[str] = []  # every line received, for assertions
        self.realtime: list[int] = []  # every real-time byte received
        self.sent: list[str] = []  # every line sent back
        self.jogs_started = 0
        self.opens = 0  # how often the port was opened
        self.port_open = False
        self._reports = 0
        self._lock = threading.Lock()
        self._links = 0  # counts unplug/replug: the serving loop drops a half-read line across them
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.master: int | None = None
        self._open_pty()
        self._thread = threading.Thread(target=self._serve, name="fake-grbl", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------- transport
    @property
    def port(self) -> str:
        return self.link_path

    def _open_pty(self) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave)
        name = os.ttyname(slave)
        os.close(slave)  # held by nobody: the master hangs up until the driver opens the slave
        if os.path.lexists(self.link_path):
            os.unlink(self.link_path)
        os.symlink(name, self.link_path)
        self.port_open = False

    def unplug(self) -> None:
        """The USB cable is pulled: the pty goes away under the driver."""
        with self._lock:
            self._links += 1
            master, self.master = self.master, None
            os.close(master)
            os.unlink(self.link_path)

    def replug(self, *, reset: bool = True) -> None:
        """A new board appears at the same path (power-cycled: position zero, Idle or Alarm)."""
        with self._lock:
            self._links += 1
            self._open_pty()
            if reset:
                self._power_up()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._lock:
            if self.master is not None:
                try:
                    os.close(self.master)
                except OSError:
                    pass
                self.master = None
        if os.path.lexists(self.link_path):
            os.unlink(self.link_path)

    def __enter__(self) -> FakeGrbl:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _send(self, text: str) -> None:
        if self.master is not None and not self.silent:
            self.sent.append(text)
            try:
                os.write(self.master, (text + "\r\n").encode("ascii"))
            except OSError:
                pass

    # ------------------------------------------------------------- the machine's own buttons
    def press_feed_hold(self) -> None:
        """The feed-hold button on the machine (the same as ``!``, not on the serial line)."""
        with self._lock:
            self._realtime(ord("!"))

    def press_feed_hold_in_motion(self, timeout_s: float = 5.0) -> None:
        """The feed-hold button, pressed while the machine moves: a host behind its segmented jog
        leaves the machine idle at a segment's end for a moment, and a hold there does nothing."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                self._tick(time.monotonic())
                if self.motion is not None:
                    self._realtime(ord("!"))
                    return
            time.sleep(0.001)
        raise AssertionError(f"the machine did not move within {timeout_s} s")

    def press_reset(self) -> None:
        """The reset button on the machine (the same as 0x18, not on the serial line)."""
        with self._lock:
            self._reset(time.monotonic())

    def trigger_alarm(self, code: int) -> None:
        """A limit switch (1), or another alarm: motion stops dead, then as GRBL 1.1 reports it."""
        with self._lock:
            now = time.monotonic()
            self._tick(now)
            self.motion, self.queue, self.held, self.homing_until = None, [], None, None
            self.cancelling = False
            self._alarm(code)

    # ------------------------------------------------------------- main loop
    def _serve(self) -> None:
        line = bytearray()
        prev = 0
        link = self._links
        while not self._stop.is_set():
            fd = self.master
            if fd is None:
                time.sleep(0.005)
                continue
            try:
                poller = select.poll()
                poller.register(fd, select.POLLIN)
                events = poller.poll(2)
            except (OSError, ValueError):  # closed under us by unplug()
                events = []
                time.sleep(0.005)
            hung_up = any(ev & select.POLLHUP for _, ev in events)
            with self._lock:
                # unplug() and replug() close and reopen the pty, and the new one may get the old
                # fd number: read only under the lock and only from the link seen at poll(), and
                # drop a half-read line when the cable changed (its bytes are gone with the cable).
                data = b""
                now = time.monotonic()
                if link != self._links:
                    link = self._links
                    line.clear()
                elif fd == self.master:
                    if hung_up:
                        self.port_open = False
                    else:
                        if not self.port_open:
                            self.port_open = True
                            self.opens += 1
                            if self.reboot_on_open:
                                self._power_up(booting=True)
                        if any(ev & select.POLLIN for _, ev in events):
                            try:
                                data = os.read(fd, 1024)
                            except OSError:
                                data = b""
                for byte in data:
                    if self.booting_until is not None:
                        continue  # the bootloader hears nothing of it
                    if self.garbage:
                        self._send("\x7f\x13 ?=#@ garbled")
                    elif byte in REALTIME:
                        self.realtime.append(byte)
                        self._realtime(byte)
                    elif byte in (10, 13):
                        if not (byte == 10 and prev == 13):  # CR LF is one line end
                            text = line.decode("ascii", errors="replace").strip()
                            line.clear()
                            self.lines.append(text)
                            if not self.critical:  # lines sent during a critical alarm are lost
                                self._line(text)
                    else:
                        line.append(byte)
                    prev = byte
                self._tick(now)
            if hung_up:
                time.sleep(0.005)  # poll() returns at once while nobody has the port open

    def _power_up(self, *, booting: bool = False) -> None:
        self.motion, self.queue, self.held, self.pos = None, [], None, [0.0, 0.0, 0.0]
        self.homing_until, self.critical, self.relative, self.cancelling = None, False, False, False
        self.state, self.substate = ("Alarm" if self.start_in_alarm else "Idle"), None
        self._reports = 0
        self.booting_until = time.monotonic() + self.boot_time_s if booting else None

    def _tick(self, now: float) -> None:
        if self.booting_until is not None and now >= self.booting_until:
            self.booting_until = None
            self._banner()
        if self.homing_until is not None and now >= self.homing_until:
            self.homing_until = None
            if self.fail_homing:
                self._send(f"ALARM:{self.fail_homing}")
                self._send("ok")
                self.state = "Alarm"
                self._banner()  # a homing failure resets GRBL itself
                return
            pull = -float(self.settings[27])
            self.pos, self.state = [pull, pull, pull], "Idle"
            self._send("ok")
        if self.motion is not None:
            self.pos = self.motion.position(now)
            if self.motion.done(now):
                self.motion = None
                if self.cancelling:
                    self.cancelling, self.queue = False, []
                if self.state == "Hold":
                    self.substate = 0  # hold complete: ready to resume with '~'
                elif self.queue:
                    self._start(*self.queue.pop(0), now, state=self.state)
                elif self.state in ("Jog", "Run"):
                    self.state = "Idle"

    def _banner(self) -> None:
        self._reports = 0
        self._send(f"Grbl {self.version} ['$' for help]")
        if self.state == "Alarm":
            self._send("[MSG:'$H'|'$X' to unlock]")

    def _alarm(self, code: int) -> None:
        self.state, self.substate = "Alarm", None
        self.critical = code in CRITICAL_ALARMS
        self._send(f"ALARM:{code}")
        if self.critical:
            self._send("[MSG:Reset to continue]")

    # ------------------------------------------------------------- real-time commands
    def _realtime(self, byte: int) -> None:
        now = time.monotonic()
        self._tick(now)
        if self.critical and byte != 0x18:
            return  # a critical alarm answers nothing, not even '?', until a reset
        if self.ignores_stops and byte in (ord("!"), 0x85):
            return
        if byte == ord("?"):
            if self.drop_reports > 0:
                self.drop_reports -= 1
            elif self.homing_until is None:  # no reports during homing
                self._send(self._report(now))
        elif byte == ord("!"):
            if self.state == "Jog" and self.motion is not None:
                self._decelerate(now)  # any hold cancels a jog: decelerate, flush, back to Idle
            elif self.state == "Run" and self.motion is not None:
                self.held = (self.motion_target(), self.motion_feed)
                self._decelerate(now)
                self.state, self.substate = "Hold", 1
            elif self.state in ("Idle", "Run"):
                self.state, self.substate = "Hold", 0
        elif byte == 0x85:
            if self.state == "Jog" and self.motion is not None:
                self._decelerate(now)
        elif byte == ord("~"):
            if self.state == "Hold" and self.substate == 0:
                self.state, self.substate = "Idle", None
                if self.held is not None:
                    target, feed = self.held
                    self.held = None
                    self._start(target, feed, now, state="Run")
        elif byte == 0x18:
            self._reset(now)

    def _decelerate(self, now: float) -> None:
        m = self.motion
        _, v = m.s_v(now)
        if self.state == "Jog":
            self.queue.clear()
            self.cancelling = True  # jogs sent until it is at rest are flushed with the planner
        self.motion = Motion(m.position(now), m.unit, 0.0, v, v, m.a, now, decel_only=True)

    def _reset(self, now: float) -> None:
        alarm = None
        if self.homing_until is not None:
            alarm = 6
        elif self.motion is not None and self.motion.s_v(now)[1] > 0:
            alarm = 3  # Jog, Run, or Hold:1 still decelerating
        if self.motion is not None:
            self.pos = self.motion.position(now)
        self.motion, self.queue, self.held, self.homing_until = None, [], None, None
        self.critical = self.cancelling = False
        if alarm is not None:
            self._send(f"ALARM:{alarm}")
            self.state = "Alarm"
        elif self.state != "Alarm":
            self.state = "Idle"  # an alarm survives a reset; Hold, Jog and Run do not
        self.substate = None
        self._banner()

    def _report(self, now: float) -> str:
        state = self.state if self.substate is None else f"{self.state}:{self.substate}"
        speed = self.motion.s_v(now)[1] * 60.0 if self.motion else 0.0
        fields = [state]
        if int(self.settings[10]) & 1:
            fields.append("MPos:" + ",".join(f"{v:.3f}" for v in self.pos))
        else:
            fields.append("WPos:" + ",".join(f"{p - w:.3f}" for p, w in zip(self.pos, self.wco, strict=True)))
        fields.append(f"FS:{speed:.0f},0")
        if self._reports % 10 == 0:
            fields.append("WCO:" + ",".join(f"{w:.3f}" for w in self.wco))
        self._reports += 1
        return "<" + "|".join(fields) + ">"

    # ------------------------------------------------------------- lines
    def _line(self, text: str) -> None:
        cmd = text.replace(" ", "").upper()
        if self.homing_until is not None:
            return  # GRBL does not read lines while homing; the host waits for $H's ok
        at_rest = self.state in ("Idle", "Alarm")
        if cmd == "":
            self._send("ok")
        elif cmd in ("$$", "$I"):
            if not at_rest:
                self._send("error:8")
            elif cmd == "$I":
                self._send(f"[VER:{self.version}.20190830:]")
                self._send("[OPT:V,15,128]")
                self._send("ok")
            else:
                for key in sorted(self.settings):
                    value = self.settings[key]
                    self._send(f"${key}={value:.3f}" if isinstance(value, float) else f"${key}={value}")
                self._send("ok")
        elif cmd == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._send("[MSG:Caution: Unlocked]")
            self._send("ok")
        elif cmd == "$H":
            if not self.settings[22]:
                self._send("error:5")
            elif not at_rest:
                self._send("error:8")
            else:
                self.state = "Home"
                self.homing_until = time.monotonic() + self.homing_time_s
        elif cmd.startswith("$J="):
            self._jog(cmd[3:])
        elif re.fullmatch(r"\$\d+=[-+0-9.]+", cmd):
            if self.state != "Idle":
                self._send("error:8")
                return
            key, value = cmd[1:].split("=")
            self.settings[int(key)] = float(value)
            self._send("ok")
        elif cmd.startswith("$"):
            self._send("error:3")
        elif self.state in ("Alarm", "Jog"):
            self._send("error:9")  # G-code is locked out during alarm or jog (G4 P0 included)
        elif re.fullmatch(r"(G21|G90|G91|G4P[0-9.]+)+", cmd):
            self.relative = "G91" in cmd or (self.relative and "G90" not in cmd)
            self._send("ok")
        elif re.fullmatch(r"G[01]([XYZF][-+]?[0-9.]+)+", cmd):
            self._gcode_move(cmd)
        else:
            self._send("error:20")

    def _gcode_move(self, cmd: str) -> None:
        """``G0``/``G1`` in work coordinates: a ``Run``; a target beyond the soft limits is ALARM:2."""
        words = dict(_WORD.findall(cmd[2:]))
        feed = float(words["F"]) if "F" in words else (self.settings[110] if cmd[1] == "0" else None)
        if not feed or feed <= 0:
            self._send("error:22")
            return
        base = self.queue[-1][0] if self.queue else (self.motion_target() if self.motion else self.pos)
        target = list(base)
        for i, axis in enumerate("XYZ"):
            if axis in words:
                target[i] = base[i] + float(words[axis]) if self.relative else float(words[axis]) + self.wco[i]
        if int(self.settings[20]) and not self._inside(target):
            self.motion, self.queue = None, []
            self._alarm(2)  # no 'ok': GRBL halts in the critical alarm before answering
            return
        self._queue_or_start(target, feed, time.monotonic(), state="Run")
        self._send("ok")

    def _inside(self, target) -> bool:
        return all(-float(self.settings[130 + i]) - 1e-9 <= target[i] <= 1e-9 for i in range(3))

    def _jog(self, body: str) -> None:
        if self.state not in ("Idle", "Jog"):
            self._send("error:9" if self.state == "Alarm" else "error:8")
            return
        words = _WORD.findall(body)
        if "".join(k + v for k, v in words) != body:
            self._send("error:16")
            return
        relative, machine, inches = False, False, False
        axes: dict[str, float] = {}
        feed = None
        for key, value in words:
            if key == "G":
                code = float(value)
                if code in (20, 21):
                    inches = code == 20
                elif code in (90, 91):
                    relative = code == 91
                elif code == 53:
                    machine = True
                else:
                    self._send("error:16")
                    return
            elif key in "XYZ":
                axes[key] = float(value)
            elif key == "F":
                feed = float(value)
            else:
                self._send("error:16")
                return
        if feed is None or feed <= 0:
            self._send("error:22")
            return
        if not axes:
            self._send("error:26")
            return
        scale = 25.4 if inches else 1.0
        base = self.queue[-1][0] if self.queue else (self.motion_target() if self.motion else self.pos)
        target = list(base)
        for i, axis in enumerate("XYZ"):
            if axis in axes:
                value = axes[axis] * scale
                if relative:
                    target[i] = base[i] + value
                else:
                    target[i] = value + (0.0 if machine else self.wco[i])
        if int(self.settings[20]) and not self._inside(target):
            self._send("error:15")
            return
        if not self.cancelling:  # planned, then flushed when a jog cancel ends (GRBL's plan_reset)
            self._queue_or_start(target, feed * scale, time.monotonic(), state="Jog")
        self._send("ok")

    def _queue_or_start(self, target, feed_mm_min: float, now: float, *, state: str) -> None:
        if self.motion is None:
            self._start(target, feed_mm_min, now, state=state)
        elif not self.queue and state == "Jog" and self._continues(target, now):
            self._blend(target, feed_mm_min, now)
        else:
            self.queue.append((target, feed_mm_min))

    def _continues(self, target, now: float) -> bool:
        """Whether ``target`` lies straight ahead of the running jog (so the planner blends it in)."""
        here = self.motion.position(now)
        delta = [t - p for t, p in zip(target, here, strict=True)]
        length = math.sqrt(sum(d * d for d in delta))
        return length > 1e-6 and sum(d * u for d, u in zip(delta, self.motion.unit, strict=True)) > length * (1 - 1e-9)

    def _blend(self, target, feed_mm_min: float, now: float) -> None:
        """Go on to ``target`` from where the running jog is, at its speed: no stop in between."""
        m = self.motion
        here, (_, v) = m.position(now), m.s_v(now)
        length = math.sqrt(sum((t - p) ** 2 for t, p in zip(target, here, strict=True)))
        vmax = self._vmax(m.unit, feed_mm_min)
        self.motion = Motion(here, m.unit, length, min(v, vmax), vmax, m.a, now)
        self.motion_feed = feed_mm_min

    def _vmax(self, unit, feed_mm_min: float) -> float:
        """The feed, capped by each axis's ``$11x`` max rate, mm/s."""
        vmax = feed_mm_min / 60.0
        for i, u in enumerate(unit):
            if abs(u) > 1e-12:
                vmax = min(vmax, self.settings[110 + i] / 60.0 / abs(u))
        return vmax

    def motion_target(self) -> list[float]:
        m = self.motion
        return [p + u * m.length for p, u in zip(m.p0, m.unit, strict=True)]

    def _start(self, target, feed_mm_min: float, now: float, *, state: str = "Jog") -> None:
        delta = [t - p for t, p in zip(target, self.pos, strict=True)]
        length = math.sqrt(sum(d * d for d in delta))
        if length < 1e-6:
            return
        unit = [d / length for d in delta]
        accel = math.inf
        for i, u in enumerate(unit):
            if abs(u) > 1e-12:
                accel = min(accel, self.settings[120 + i] / abs(u))
        self.motion = Motion(self.pos, unit, length, 0.0, self._vmax(unit, feed_mm_min), accel, now)
        self.motion_feed = feed_mm_min
        self.state, self.substate = state, None
        if state == "Jog":
            self.jogs_started += 1
