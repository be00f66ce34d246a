"""Jog: STOP and Unlock (always visible), +X/-X/+Y/-Y/+Z/-Z with step sizes, hold-to-jog,
go-to, home and the position readout.

Every button only posts a stage command to the state's motion worker (STOP excepted: it
acts at once). Machine coordinates: +z moves the sensor up, away from the object.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from tactile_studio.studio.state import Sample, StudioState

STEPS_MM = ("0.1", "0.5", "1", "2", "6")
DEFAULT_STEP_MM = "1"
AXES = {"X": 0, "Y": 1, "Z": 2}
HOLD_HZ = 10.0  # hold-to-jog: the browser repeats the hold message this often while pressed
HOLD_START_S = 0.4  # a press longer than this is a hold (continuous jog), shorter is a click (one step)
HOLD_GAP_S = 0.35  # hold messages further apart than this belong to a new press
HOLD_STEP_MAX_MM = 1.0  # a continuous jog moves at most this far per hold message


def format_position(position_mm, stage_state: str) -> str:
    """The readout line: ``**Position:** x 0.000  y 0.000  z 8.500 mm (idle)``."""
    if position_mm is None:
        return f"**Position:** - ({stage_state})"
    x, y, z = (float(v) + 0.0 for v in np.round(np.asarray(position_mm, dtype=float), 3))  # no "-0.000"
    state = "**LOCKED**: press Unlock" if stage_state == "locked" else stage_state
    return f"**Position:** x {x:.3f} &nbsp; y {y:.3f} &nbsp; z {z:.3f} mm ({state})"


class _Hold:
    __slots__ = ("start", "last", "messages", "continuous")

    def __init__(self, now: float):
        self.start = self.last = now
        self.messages = 1
        self.continuous = False


class JogPanel:
    """The stop bar (:meth:`build_stop_bar`, at the top of the page) and the Jog tab (:meth:`build`)."""

    def __init__(self, state: StudioState):
        self.state = state
        self._holds: dict[str, _Hold] = {}
        self._clicked_s: dict[str, float] = {}  # when each button was last released (clicked)
        self._hold_lock = threading.Lock()
        self._readout_text = ""
        self._last_readout_s = 0.0

    def build_stop_bar(self, gui) -> None:
        self.stop = gui.add_button("STOP", color="red", icon="hand-stop",
                                   hint="halt the stage and any running job; locked until Unlock")
        self.stop.on_click(lambda _: self.state.emergency_stop())
        self.unlock = gui.add_button("Unlock", icon="lock-open", hint="clear a stop or alarm")
        self.unlock.on_click(lambda _: self.state.post_unlock())
        self.readout = gui.add_markdown(format_position(None, "starting"))

    def build(self, gui) -> None:
        self.step = gui.add_dropdown("Step (mm)", STEPS_MM, initial_value=DEFAULT_STEP_MM)
        for axis in AXES:
            for sign in ("+", "-"):
                label = f"{sign}{axis}"
                hint = {"+Z": "up, away from the object", "-Z": "down, into the object"}.get(label)
                button = gui.add_button(label, hint=hint)
                button.on_click(lambda _, lab=label: self._click(lab))
                button.on_hold(lambda _, lab=label: self._hold(lab), callback_hz=HOLD_HZ)
        limits = self.state.limits
        start = self.state.start_mm if self.state.start_mm is not None else limits.clip(np.zeros(3))
        self.target = gui.add_vector3("Target (mm)", tuple(float(v) for v in start), min=tuple(limits.lower),
                                      max=tuple(limits.upper), step=0.1)
        go = gui.add_button("Go to", icon="target")
        go.on_click(lambda _: self.state.post_move_to(self.target.value))
        home = gui.add_button("Home", icon="home", hint="lift to the top, then go above the object's start")
        home.on_click(lambda _: self.state.post_home())
        gui.add_markdown(f"<small>Travel: x {limits.x_mm}, y {limits.y_mm}, z {limits.z_mm} mm; "
                         "hold a jog button to move continuously.</small>")

    # -- GUI callbacks: post and return -------------------------------------------------
    def _delta(self, label: str, step_mm: float) -> np.ndarray:
        delta = np.zeros(3)
        delta[AXES[label[1]]] = step_mm if label[0] == "+" else -step_mm
        return delta

    def _click(self, label: str) -> None:
        with self._hold_lock:
            hold = self._holds.pop(label, None)
            self._clicked_s[label] = time.monotonic()
        if hold is not None and hold.continuous:
            self.state.cancel_pending_moves()  # released after a hold: jog cancel
            return
        self.state.post_move_by(self._delta(label, float(self.step.value)))

    def _hold(self, label: str) -> None:
        now = time.monotonic()
        with self._hold_lock:
            if now - self._clicked_s.get(label, -1e9) < HOLD_GAP_S:
                return  # a late hold message of a click that is already handled (callbacks run in a pool)
            hold = self._holds.get(label)
            if hold is None or now - hold.last > HOLD_GAP_S:
                self._holds[label] = _Hold(now)
                return
            hold.last = now
            hold.messages += 1
            # Count the browser's hold messages (sent at HOLD_HZ while pressed) rather than
            # trusting arrival times: on a loaded machine a burst of late messages from a
            # quick click must not turn it into a continuous jog (whose release sends no step).
            if now - hold.start < HOLD_START_S or hold.messages < HOLD_START_S * HOLD_HZ:
                return
            hold.continuous = True
        self.state.post_move_by(self._delta(label, min(float(self.step.value), HOLD_STEP_MAX_MM)))

    # -- render thread --------------------------------------------------------------------
    def update(self, sample: Sample) -> None:
        now = time.monotonic()
        if now - self._last_readout_s < 0.1:
            return
        self._last_readout_s = now
        text = format_position(sample.position_mm, sample.stage_state)
        if text != self._readout_text:
            self._readout_text = text
            self.readout.content = text
