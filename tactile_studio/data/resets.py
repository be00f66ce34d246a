"""Reset hooks: how a task gets back to its start between episodes.

The simulator resets itself (seeded). Hardware needs help: wait for the ball to roll back
down its curved surface or the stick's springs to centre it, send a line to a resetter
on its own serial port (the paper wound a thread on a motor for the die), or ask the user.
A hook is any callable ``hook(rig, rng)``; :func:`reset_for` builds the one a rig's
``rig.toml`` asks for (its ``[reset]`` table, see docs/real-rig.md).
"""

from __future__ import annotations

import errno
import logging
import math
import time
from collections.abc import Callable

import numpy as np

from tactile_studio.errors import ConfigError, DeviceNotConnectedError, DevicePortBusyError, DeviceTimeoutError
from tactile_studio.rig import Rig
from tactile_studio.rig.base import lift as lift_stage

log = logging.getLogger(__name__)

ResetHook = Callable[[Rig, np.random.Generator], None]
DEFAULT_WAIT_S = 2.0  # hardware without a [reset] table: lift and wait this long


def lift(rig: Rig) -> None:
    """Move straight up to the start height (or the top of the travel), never down."""
    lift_stage(rig.stage, None if rig.start_mm is None else rig.start_mm[2])


def sim_reset(rig: Rig, rng: np.random.Generator) -> None:
    """The simulator's own seeded reset."""
    rig.reset(seed=rng)


def _seconds(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < math.inf:
        raise ConfigError(f"{name} must be a finite number of seconds >= 0, got {value!r}")
    return float(value)


class WaitReset:
    """Lift, then wait for the object to return by itself (bowl, springs).

    Args:
        seconds: how long the object takes to come back, s.
    """

    def __init__(self, seconds: float = DEFAULT_WAIT_S):
        self.seconds = _seconds("WaitReset.seconds", seconds)

    def __call__(self, rig: Rig, rng: np.random.Generator) -> None:
        lift(rig)
        time.sleep(self.seconds)

    def __repr__(self) -> str:
        return f"WaitReset(seconds={self.seconds:g})"


class SerialLineReset:
    """Lift, send one line to a resetter on its own serial port, wait for its answer line.

    The port is opened (for exclusive use) for each reset and closed after it. Whatever the
    resetter answers first is kept in :attr:`last_answer`; no answer within ``wait_s`` is not
    an error (a resetter may be a motor that never talks back): the wait was its time.

    Args:
        url: the resetter's serial port, or any URL pyserial's ``serial_for_url`` opens
            (``loop://``, ``socket://host:port``).
        line: the line sent; a newline is added.
        baud: the baud rate.
        wait_s: the longest wait for the answer line (and for the write), s.

    Raises (when called):
        DeviceNotConnectedError: the port cannot be opened, or fails while in use.
        DevicePortBusyError: another program holds the port.
        DeviceTimeoutError: the line could not be written within ``wait_s``.
    """

    def __init__(self, url: str, line: str = "RESET", *, baud: int = 115200, wait_s: float = 3.0):
        if not isinstance(url, str) or not url.strip():
            raise ConfigError(f"SerialLineReset.url must name the resetter's serial port or URL, got {url!r}")
        self.url, self.line, self.baud = url.strip(), line.strip(), baud
        self.wait_s = _seconds("SerialLineReset.wait_s", wait_s)
        self.last_answer: str | None = None  # the resetter's first answer line of the last reset (None: silent)

    def _open(self):
        import serial  # pyserial

        try:
            return serial.serial_for_url(self.url, baudrate=self.baud, timeout=0.05, write_timeout=self.wait_s,
                                         exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            if getattr(exc, "errno", None) in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY) \
                    or "exclusively lock" in str(exc):
                raise DevicePortBusyError(f"the resetter's port {self.url!r} ([reset] port) is in use by another "
                                          "program; close that program, or give the resetter's own port") from exc
            raise DeviceNotConnectedError(
                f"could not open the resetter's port {self.url!r} ([reset] port): {exc}. Check that the resetter is "
                "plugged in and powered, list ports with `ls /dev/ttyUSB* /dev/ttyACM*`, make sure you may use it "
                "(group 'dialout'), and that it is not the stage's port") from exc

    def __call__(self, rig: Rig, rng: np.random.Generator) -> None:
        import serial  # pyserial

        lift(rig)
        self.last_answer = None
        with self._open() as port:
            try:
                port.reset_input_buffer()  # an answer left over from an earlier reset is not this one's
                port.write((self.line + "\n").encode())
                port.flush()
                self.last_answer = self._answer(port)
            except serial.SerialTimeoutException as exc:
                raise DeviceTimeoutError(f"the resetter on {self.url!r} did not take the line {self.line!r} "
                                         f"within {self.wait_s:g} s ([reset] wait_s); is it running?") from exc
            except (serial.SerialException, OSError) as exc:
                raise DeviceNotConnectedError(f"the resetter's port {self.url!r} failed during the reset: {exc}; "
                                              "check its cable") from exc
        if self.last_answer is None:
            log.info("the resetter on %s gave no answer within %.3g s; going on", self.url, self.wait_s)
        else:
            log.debug("the resetter on %s answered %r", self.url, self.last_answer)

    def _answer(self, port) -> str | None:
        """The first non-empty line the resetter sends before ``wait_s`` is up (None: none)."""
        deadline = time.monotonic() + self.wait_s
        buf = b""
        while True:
            lines = buf.replace(b"\r", b"\n").split(b"\n")
            for done in lines[:-1]:
                if done.strip():
                    return done.decode(errors="replace").strip()
            buf = lines[-1]
            if time.monotonic() >= deadline:
                return buf.decode(errors="replace").strip() or None  # a last line without its newline counts
            buf += port.read(max(1, port.in_waiting))  # at most the port's 0.05 s timeout per read

    def __repr__(self) -> str:
        return f"SerialLineReset({self.url!r}, {self.line!r}, baud={self.baud}, wait_s={self.wait_s:g})"


class PromptReset:
    """Lift, then let a person reset the object; ``ask(message)`` returns when they are done.

    ``ask`` may raise to stop (the CLI raises collection's ``Cancelled`` on Ctrl-C or EOF).
    """

    def __init__(self, ask: Callable[[str], None]):
        self.ask = ask

    def __call__(self, rig: Rig, rng: np.random.Generator) -> None:
        lift(rig)
        self.ask(f"reset the {rig.task or 'object'} to its start position under the lifted sensor")


def reset_for(rig: Rig, *, ask: Callable[[str], None] | None = None) -> ResetHook:
    """The reset hook of ``rig``: the simulator's own reset, else its rig.toml's ``[reset]``.

    Args:
        rig: an open rig; on hardware its ``reset_config`` (None: lift and wait 2 s).
        ask: how to ask a person (``ask(message)`` returns when they are done); needed
            only by ``kind = "prompt"``.

    Raises:
        ConfigError: ``kind = "prompt"`` without ``ask`` (the studio cannot prompt).
    """
    if rig.is_simulated:
        return sim_reset
    config = rig.reset_config
    if config is None:
        return WaitReset()
    if config.kind == "wait":
        return WaitReset(config.seconds)
    if config.kind == "serial":
        return SerialLineReset(config.port, config.line, baud=config.baud, wait_s=config.wait_s)
    if config.kind == "prompt":
        if ask is None:
            raise ConfigError(f"{rig.spec}: [reset] kind = \"prompt\" asks a person at a terminal: run "
                              f"`tactile-studio collect --rig {rig.spec} ...` (the studio cannot prompt), or choose "
                              "kind = \"wait\" or \"serial\"")
        return PromptReset(ask)
    raise ConfigError(f"{rig.spec}: unknown [reset] kind {config.kind!r}; valid kinds: wait, serial, prompt")
