"""Reset hooks: how a task gets back to its start between episodes.

The simulator resets itself (seeded). Hardware needs help: wait for the ball to roll back
down its curved surface or the stick's springs to centre it, send a line to a resetter
on its own serial port (the paper wound a thread on a motor for the die), or ask the user.
A hook is any callable ``hook(rig, rng)``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from tactile_studio.rig import Rig
from tactile_studio.rig.base import lift as lift_stage

ResetHook = Callable[[Rig, np.random.Generator], None]


def lift(rig: Rig) -> None:
    """Move straight up to the start height (or the top of the travel), never down."""
    lift_stage(rig.stage, None if rig.start_mm is None else rig.start_mm[2])


def sim_reset(rig: Rig, rng: np.random.Generator) -> None:
    """The simulator's own seeded reset."""
    rig.reset(seed=rng)


class WaitReset:
    """Lift, then wait for the object to return by itself (bowl, springs)."""

    def __init__(self, seconds: float = 2.0):
        self.seconds = float(seconds)

    def __call__(self, rig: Rig, rng: np.random.Generator) -> None:
        lift(rig)
        time.sleep(self.seconds)


class SerialLineReset:
    """Lift, send one line to a resetter on its own serial port, wait for it to finish."""

    def __init__(self, url: str, line: str = "RESET", *, baud: int = 115200, wait_s: float = 3.0):
        self.url, self.line, self.baud, self.wait_s = url, line, baud, wait_s

    def __call__(self, rig: Rig, rng: np.random.Generator) -> None:
        import serial  # pyserial

        lift(rig)
        with serial.serial_for_url(self.url, baudrate=self.baud, timeout=self.wait_s) as port:
            port.write((self.line.strip() + "\n").encode())
            port.flush()
            port.readline()  # an answer, or the timeout: either way the resetter has had its time


class PromptReset:
    """Lift, then let a person reset the object; ``ask(message)`` returns when they are done."""

    def __init__(self, ask: Callable[[str], None]):
        self.ask = ask

    def __call__(self, rig: Rig, rng: np.random.Generator) -> None:
        lift(rig)
        self.ask(f"reset the {rig.task or 'object'} to its start position, then continue")


def default_reset(rig: Rig) -> ResetHook:
    """The simulator's reset for simulated rigs, a 2 s wait for hardware."""
    return sim_reset if rig.is_simulated else WaitReset()
