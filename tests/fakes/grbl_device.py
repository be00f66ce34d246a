"""A fake GRBL 1.1 board on a pseudo-terminal, behaving as the GRBL 1.1 documents say.

The driver opens ``FakeGrbl.port`` (a symlink to the pty's slave end) with pyserial, so
its own serial code runs unchanged. The fake thread serves the master end:

- real-time bytes ``?`` ``!`` ``~`` 0x18 0x85 are picked out of the stream at once;
- lines answer ``ok`` / ``error:N``; ``$$`` prints settings; ``$X``, ``$H``, ``$J=``;
- jogs follow a trapezoidal profile from the feed, ``$11x`` max rates and ``$12x``
  accelerations, so a status report goes Idle -> Jog -> Idle in real time; a jog queued
  behind one in the same direction blends into it (the planner's junction at full speed);
- ``error:15`` for jog targets outside its own soft limits ([-$13x, 0], when ``$20=1``);
- a soft reset while moving gives ``ALARM:3``, the banner and the unlock reminder;
- :meth:`unplug` makes the port vanish, :meth:`replug` brings a new one at the same path.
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
        start_in_alarm: start (and reset) into Alarm with the unlock reminder, as with homing lock.
        garbage: answer everything with noise and never a banner (a wrong device or baud rate).
        silent: never answer at all.
        wco: the work coordinate offset, reported with ``WPos`` when ``$10=0``.
        homing_time_s: how long ``$H`` takes.
    """

    def __init__(self, link_path, *, settings=None, version="1.1h", start_in_alarm=False, garbage=False,
                 silent=False, wco=(0.0, 0.0, 0.0), homing_time_s=0.2):
        self.link_path = str(link_path)
        self.settings = dict(DEFAULT_SETTINGS)
        self.settings.update(settings or {})
        self.version, self.garbage, self.silent = version, garbage, silent
        self.wco, self.homing_time_s = tuple(wco), homing_time_s
        self.state = "Alarm" if start_in_alarm else "Idle"
        self.substate: int | None = None
        self.pos = [0.0, 0.0, 0.0]  # machine position, mm
        self.motion: Motion | None = None
        self.queue: list[tuple[list[float], float]] = []  # queued jog targets (machine mm) and feeds
        self.homing_until: float | None = None
        self.lines: list[str] = []  # every line received, for assertions
        self.realtime: list[int] = []  # every real-time byte received
        self.jogs_started = 0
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
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        if os.path.lexists(self.link_path):
            os.unlink(self.link_path)
        os.symlink(os.ttyname(self.slave), self.link_path)

    def unplug(self) -> None:
        """The USB cable is pulled: the pty goes away under the driver."""
        with self._lock:
            self._links += 1
            master, self.master = self.master, None
            os.close(self.slave)
            os.close(master)
            os.unlink(self.link_path)

    def replug(self, *, reset: bool = True) -> None:
        """A new board appears at the same path (power-cycled: position zero, Idle or Alarm)."""
        with self._lock:
            self._links += 1
            self._open_pty()
            if reset:
                self.motion, self.queue, self.pos = None, [], [0.0, 0.0, 0.0]

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._lock:
            if self.master is not None:
                for fd in (self.master, self.slave):
                    try:
                        os.close(fd)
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
            try:
                os.write(self.master, (text + "\r\n").encode("ascii"))
            except OSError:
                pass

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
                ready, _, _ = select.select([fd], [], [], 0.002)
            except OSError:  # closed under us by unplug()
                ready = []
                time.sleep(0.005)
            with self._lock:
                # unplug() and replug() close and reopen the pty, and the new one may get the old
                # fd number: read only under the lock and only from the link seen at select(), and
                # drop a half-read line when the cable changed (its bytes are gone with the cable).
                data = b""
                if link != self._links:
                    link = self._links
                    line.clear()
                elif ready and fd == self.master:
                    try:
                        data = os.read(fd, 1024)
                    except OSError:
                        data = b""
                for byte in data:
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
                            self._line(text)
                    else:
                        line.append(byte)
                    prev = byte
                self._tick(time.monotonic())

    def _tick(self, now: float) -> None:
        if self.homing_until is not None and now >= self.homing_until:
            self.homing_until = None
            pull = -float(self.settings[27])
            self.pos, self.state = [pull, pull, pull], "Idle"
            self._send("ok")
        if self.motion is not None:
            self.pos = self.motion.position(now)
            if self.motion.done(now):
                self.motion = None
                if self.queue:
                    self._start(*self.queue.pop(0), now)
                elif self.state == "Jog":
                    self.state = "Idle"

    # ------------------------------------------------------------- real-time commands
    def _realtime(self, byte: int) -> None:
        now = time.monotonic()
        self._tick(now)
        if byte == ord("?"):
            if self.homing_until is None:  # no reports during homing
                self._send(self._report(now))
        elif byte in (ord("!"), 0x85):
            if self.state == "Jog" and self.motion is not None:
                self._decelerate(now)  # jog cancel: decelerate, flush, back to Idle
            elif byte == ord("!") and self.state == "Idle":
                self.state, self.substate = "Hold", 0
        elif byte == ord("~"):
            if self.state == "Hold":
                self.state, self.substate = "Idle", None
        elif byte == 0x18:
            self._reset(now)

    def _decelerate(self, now: float) -> None:
        m = self.motion
        _, v = m.s_v(now)
        self.queue.clear()
        self.motion = Motion(m.position(now), m.unit, 0.0, v, v, m.a, now, decel_only=True)

    def _reset(self, now: float) -> None:
        alarm = None
        if self.homing_until is not None:
            alarm = 6
        elif self.motion is not None and self.motion.s_v(now)[1] > 0:
            alarm = 3
        if self.motion is not None:
            self.pos = self.motion.position(now)
        self.motion, self.queue, self.homing_until = None, [], None
        if alarm is not None:
            self._send(f"ALARM:{alarm}")
            self.state = "Alarm"
        elif self.state != "Alarm":
            self.state = "Idle"
        self.substate = None
        self._reports = 0
        self._send(f"Grbl {self.version} ['$' for help]")
        if self.state == "Alarm":
            self._send("[MSG:'$H'|'$X' to unlock]")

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
        if cmd == "":
            self._send("ok")
        elif cmd == "$$":
            if self.state not in ("Idle", "Alarm"):
                self._send("error:8")
                return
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
            elif self.state not in ("Idle", "Alarm"):
                self._send("error:8")
            else:
                self.state = "Home"
                self.homing_until = time.monotonic() + self.homing_time_s
        elif cmd == "$I":
            self._send(f"[VER:{self.version}.20190830:]")
            self._send("[OPT:V,15,128]")
            self._send("ok")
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
            self._send("ok")
        else:
            self._send("error:20")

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
        if int(self.settings[20]):
            for i in range(3):
                if not (-float(self.settings[130 + i]) - 1e-9 <= target[i] <= 1e-9):
                    self._send("error:15")
                    return
        feed_mm_min = feed * scale
        now = time.monotonic()
        if self.motion is None:
            self._start(target, feed_mm_min, now)
        elif not self.queue and self._continues(target, now):
            self._blend(target, feed_mm_min, now)
        else:
            self.queue.append((target, feed_mm_min))
        self._send("ok")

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

    def _start(self, target, feed_mm_min: float, now: float) -> None:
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
        self.state = "Jog"
        self.jogs_started += 1
