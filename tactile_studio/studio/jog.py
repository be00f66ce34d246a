"""Jog: STOP and Unlock (always visible), +X/-X/+Y/-Y/+Z/-Z, the feed, keyboard jogging,
lower until contact, go-to, home and the position readout.

A jog button works as in cncjs or UGS: a tap (shorter than ``HOLD_START_S``) is one step
of the chosen size; a hold is one continuous jog toward the travel box's edge at the
chosen feed, from the press to the release (GRBL: one ``$J=`` line, then jog cancel).

How press and release reach the server. Where the page's scripts run, by the jog wire
(:mod:`~tactile_studio.studio.jogwire`): a Web Worker, whose timer does not starve on a busy
page, reports the press, "still held" every 0.1 s and the release, each with how long the
button has been down on the page's clock (:class:`~tactile_studio.studio.jogwire.JogWire`).
Otherwise by viser's own messages: viser's button sends a "hold" message when it is
pressed and then ``HOLD_HZ`` times a second while it stays down, and a click when it is
released. The callbacks here are coroutines, so viser runs them on its event loop in the
order the messages came (plain callbacks go to a thread pool, where a late hold message
could overtake the click that ended it). Hold messages are *counted*: the browser sends
them at a steady rate, so their number says how long the button was down even when they
arrive bunched on a loaded machine (a browser too busy to keep its rate still makes a hold
with fewer, spread over the hold time). On either path each "still held" keeps the running
jog alive; the motion worker stops it when they stop for ``JOG_DEADMAN_S`` (a deadman), so a
lost release can never leave the stage running, and a tab that closes stops its jog at once.
When they come back (a stall, not a release) the jog goes on, and its release makes no step
(see :class:`PressTracker`).

Keys: a small script in the page (``KEYBOARD_JS``; the jog wire's is the only other script the
studio adds) turns arrow and PgUp/PgDn keys into presses of these same buttons, so every key
takes the paths above and all the logic stays on the server.

Every button only posts work to the state's motion worker (STOP excepted: it acts at once).
Machine coordinates: +z moves the sensor up, away from the object.
"""

from __future__ import annotations

import html
import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tactile_studio.rig.guard_config import DEFAULT_MAX_FORCE_N
from tactile_studio.studio.jogwire import JogWire
from tactile_studio.studio.machine import MachineState, badge_html
from tactile_studio.studio.motion import JOG_DEADMAN_S, Jog
from tactile_studio.studio.state import Sample, StudioState

STEPS_MM = ("0.1", "0.5", "1", "2", "6")
DEFAULT_STEP_MM = "1"
AXES = {"X": 0, "Y": 1, "Z": 2}
# viser's client sends every GUI message through one sender throttled to 50 ms; at 15 Hz no
# two hold messages fall into one throttle window, so none is merged away.
HOLD_HZ = 15.0
HOLD_START_S = 0.4  # a press held this long is a hold (continuous jog); shorter is a tap (one step)
HOLD_START_MESSAGES = round(HOLD_START_S * HOLD_HZ)  # hold messages after the first that make a hold
# ...or, where the browser is too busy to keep its rate, this many spread over HOLD_START_S of
# arrival (4 messages: the button was down at least 0.2 s, longer than a click)
HOLD_SLOW_MESSAGES = 4
STALE_PRESS_S = 2.0  # a press silent this long lost its release: the next hold message is a new press
FEED_MIN_MM_MIN = 10.0
DEFAULT_FEED_MM_MIN = 600.0
PROBE_FEED_MM_MIN = 120.0  # lower until contact descends at most this fast (2 mm/s)
DEFAULT_CONTACT_FORCE_N = 0.5
DEFAULT_CONTACT_DEVIATION = 6.0  # levels, as data collection's contact test
KEYS = {"ArrowRight": "+X", "ArrowLeft": "-X", "ArrowUp": "+Y", "ArrowDown": "-Y", "PageUp": "+Z", "PageDown": "-Z"}
KEY_NAMES = {"+X": "→", "-X": "←", "+Y": "↑", "-Y": "↓", "+Z": "PgUp", "-Z": "PgDn"}
KEYS_STATUS_ID = "tactile-jog-keys-status"
SHARED_NOTICE_S = 3.0  # a shared setting's change is announced to the other tabs at most this often


def format_position(position_mm, stage_state: str) -> str:
    """The readout line: ``**Position:** x 0.000  y 0.000  z 8.500 mm (idle)``."""
    if position_mm is None:
        return f"**Position:** - ({stage_state})"
    x, y, z = (float(v) + 0.0 for v in np.round(np.asarray(position_mm, dtype=float), 3))  # no "-0.000"
    state = "**LOCKED**: press Unlock" if stage_state == "locked" else stage_state
    return f"**Position:** x {x:.3f} &nbsp; y {y:.3f} &nbsp; z {z:.3f} mm ({state})"


def clients_text(count: int) -> str:
    """The line under the readout: how many tabs watch (and may drive) the machine, and what they share."""
    if count <= 1:
        return "<small>1 browser tab connected</small>" if count == 1 else "<small>no browser tab connected</small>"
    return (f"<small>**{count} browser tabs connected**: they drive one machine and share the step, feed and "
            "go-to target (a change in one shows in all)</small>")


def _rounded(position_mm) -> tuple[float, float, float]:
    """A position for the go-to fields, to the micrometre (no "-0.0")."""
    return tuple(round(float(v), 3) + 0.0 for v in position_mm)  # type: ignore[return-value]


# -- press and release ---------------------------------------------------------------------------
@dataclass
class _Press:
    first_s: float  # when its first hold message arrived (or the first after a stall)
    last_s: float  # when its latest hold message arrived
    messages: int = 1  # hold messages since the press (or since it stalled)
    jog: Jog | None = None
    held: bool = False  # it became a hold (or stalled): its release makes no step

    def is_hold(self) -> bool:
        if self.held:  # it was jogging before a stall: one more message says the flow is back
            return self.messages >= 2
        return self.messages - 1 >= HOLD_START_MESSAGES or (
            self.messages >= HOLD_SLOW_MESSAGES and self.last_s - self.first_s >= HOLD_START_S)


class PressTracker:
    """Turns a button's hold messages and its click into taps (a step) and holds (a jog).

    Keyed by (browser, button), so two tabs never mix their presses. Not tied to viser:
    the tests drive it with their own clock.

    Args:
        start_jog: called with the key when a press becomes a hold; returns the running Jog.
        step: called with the key for a tap.
    """

    def __init__(self, start_jog: Callable[[tuple], Jog], step: Callable[[tuple], None]):
        self._start_jog, self._step = start_jog, step
        self._presses: dict[tuple, _Press] = {}
        self._lock = threading.Lock()

    def hold(self, key: tuple, now_s: float) -> None:
        """A hold message: the button is (still) down."""
        with self._lock:
            press = self._presses.get(key)
            if press is None or now_s - press.last_s > STALE_PRESS_S:
                if press is not None and press.jog is not None:
                    press.jog.release()  # its release was lost; the deadman has stopped it already
                self._presses[key] = _Press(now_s, now_s)
                return
            gap_s, press.last_s = now_s - press.last_s, now_s
            if gap_s > JOG_DEADMAN_S:
                # The messages stalled (a busy browser or connection) and the deadman ended any
                # jog. The user may still be holding: count afresh; a press that was jogging goes
                # on at the next message (and its release makes no step).
                if press.jog is not None:
                    press.jog.release()
                press.held = press.held or press.jog is not None
                press.jog, press.messages, press.first_s = None, 1, now_s
                return
            press.messages += 1
            if press.jog is not None:
                press.jog.keep_alive()
            elif press.is_hold():
                press.held = True
                press.jog = self._start_jog(key)

    def drop(self, client_id) -> None:
        """The browser's connection closed: its jogs stop now (their releases will never come)."""
        with self._lock:
            gone = [self._presses.pop(k) for k in [k for k in self._presses if k[0] == client_id]]
        for press in gone:
            if press.jog is not None:
                press.jog.release()

    def release(self, key: tuple) -> None:
        """The click that ends a press (or a plain click, e.g. from the keyboard's Enter)."""
        with self._lock:
            press = self._presses.pop(key, None)
        if press is None:
            self._step(key)  # a click without hold messages
        elif press.jog is not None:
            press.jog.release()
        elif not press.held:
            self._step(key)


# -- keyboard ------------------------------------------------------------------------------------
# viser has no key-release API: its command palette's hotkeys (GuiApi.add_command) fire on key
# down only, and its 3D view turns the camera on the arrow keys wherever the pointer is. So the
# page gets this one script, carried by an <img> whose load fails (viser renders add_html with
# innerHTML, which does not run <script> tags but does run an onerror handler). It only presses
# and releases the on-page jog buttons; the server decides what a press means. It installs its
# listeners once per page (a re-render runs it again; then it only updates the status line),
# and until it runs the status line says that keyboard jogging is off.
KEYBOARD_JS = """
(() => {
  const say = (text, ok) => {
    const el = document.getElementById("%(status)s");
    if (el) { el.textContent = text; el.style.color = ok ? "" : "#c92a2a"; }
  };
  if (!window.__tactileJogKeys) {
    const keys = %(keys)s;
    const held = new Map();  // key code -> the jog button it holds down
    let overScene = false;  // the pointer is over the 3D view (a canvas): its camera owns the keys
    const inScene = (el) => !!(el && el.closest && el.closest("canvas"));
    // Fields and widgets that use these keys themselves: text fields, sliders, dropdowns.
    const ownKeys = (el) => !!(el && el.closest && (el.isContentEditable || el.closest(
      "input, textarea, select, [role=slider], [role=combobox], [role=listbox], [role=option], [role=menuitem]")));
    const button = (label) => [...document.querySelectorAll("button")].find(
      (b) => b.textContent.trim() === label && b.getClientRects().length > 0);
    // viser's button starts its hold messages on pointerdown and stops them on pointerup;
    // the pointer id is made up, so its setPointerCapture fails harmlessly (it catches that).
    const pointer = (b, type) => b.dispatchEvent(new PointerEvent(type, {
      bubbles: true, cancelable: true, pointerId: 4242, pointerType: "mouse", button: 0,
      buttons: type === "pointerdown" ? 1 : 0}));
    const swallow = (e) => { e.preventDefault(); e.stopImmediatePropagation(); };
    window.addEventListener("pointerover", (e) => { overScene = inScene(e.target); }, true);
    document.documentElement.addEventListener("pointerleave", () => { overScene = false; });
    window.addEventListener("keydown", (e) => {
      const label = keys[e.code];
      if (!label || e.ctrlKey || e.altKey || e.metaKey) return;
      if (held.has(e.code)) { swallow(e); return; }  // the key's auto-repeat
      if (overScene || inScene(document.activeElement) || ownKeys(e.target)) return;
      const b = button(label);
      if (!b) { say("Keyboard jogging: open the Jog tab (its buttons are not on screen)", false); return; }
      if (b.disabled) { swallow(e); say("Keyboard jogging is off while the machine is stopped: press Unlock", false); return; }
      swallow(e);
      say("Keyboard jogging is on", true);
      held.set(e.code, b);
      pointer(b, "pointerdown");
    }, true);  // capture, ahead of the 3D view's camera keys
    window.addEventListener("keyup", (e) => {
      const b = held.get(e.code);
      if (!b) return;
      swallow(e);
      held.delete(e.code);
      pointer(b, "pointerup");
      b.click();  // the release
    }, true);
    // Focus lost with a key down: the key-up will never come. Stop the hold messages but send
    // no release, so that the server's deadman ends the jog and a short press makes no step.
    const dropAll = () => { held.forEach((b) => pointer(b, "pointerup")); held.clear(); };
    window.addEventListener("blur", dropAll);
    document.addEventListener("visibilitychange", () => { if (document.hidden) dropAll(); });
    window.__tactileJogKeys = true;
  }
  say("Keyboard jogging is on", true);
})();
"""


def keyboard_html() -> str:
    """The keys hint, its status line and the script (see KEYBOARD_JS)."""
    script = KEYBOARD_JS % {"status": KEYS_STATUS_ID, "keys": json.dumps(KEYS)}
    return (
        '<div style="font-size: 0.85em; padding: 0 0.75em 0.5em">'
        "<b>Keys</b> (pointer outside the 3D view, not in a field): ← → X, ↑ ↓ Y, PgUp PgDn Z; "
        "tap for a step, hold to jog.<br>"
        f'<span id="{KEYS_STATUS_ID}" style="color: #c92a2a">Keyboard jogging is off: the page script did '
        "not run (was it blocked?)</span>"
        f'<img src="data:," alt="" style="display: none" onerror="{html.escape(script, quote=True)}">'
        "</div>"
    )


# -- the panel -----------------------------------------------------------------------------------
class JogPanel:
    """The stop bar (:meth:`build_stop_bar`, at the top of the page) and the Jog tab (:meth:`build`)."""

    def __init__(self, state: StudioState):
        self.state = state
        self.presses = PressTracker(self._start_jog, self._step)  # viser's hold and click messages
        self.wire = JogWire(self._start_jog, self._step, hold_start_s=HOLD_START_S, status_id=KEYS_STATUS_ID)
        self._readout_text = ""
        self._last_readout_s = 0.0
        self.machine = MachineState("Idle")
        self._badge_html = ""
        self.moving_controls: list = []  # disabled while the machine is stopped (Locked, Alarm, Fault)
        self._shared_noticed: dict[str, float] = {}  # setting -> when another tab was last told of a change

    def build_stop_bar(self, gui) -> None:
        self.stop = gui.add_button("STOP", color="red", icon="hand-stop",
                                   hint="halt the stage and any running job; locked until Unlock")
        self.stop.on_click(lambda _: self.state.emergency_stop())
        self.unlock = gui.add_button("Unlock", icon="lock-open", hint="clear a stop or alarm")
        self.unlock.on_click(lambda _: self.state.post_unlock())
        self.badge = gui.add_html(badge_html(self.machine, []))
        self.readout = gui.add_markdown(format_position(None, "starting"))
        self.clients = gui.add_markdown(clients_text(0))

    def build(self, gui) -> None:
        state = self.state
        self.step = gui.add_dropdown("Step (mm)", STEPS_MM, initial_value=DEFAULT_STEP_MM,
                                     hint="shared by every tab: a change here shows (and is announced) in all")
        max_feed = max(FEED_MIN_MM_MIN + 10.0, math.floor(state.stage_max_feed_mm_min() / 10.0) * 10.0)
        self.feed = gui.add_slider("Feed (mm/min)", min=FEED_MIN_MM_MIN, max=max_feed, step=10.0,
                                   initial_value=min(DEFAULT_FEED_MM_MIN, max_feed),
                                   hint="shared by every tab: a change here shows (and is announced) in all")
        self.step.on_update(lambda event: self._shared_changed(event, "the step", f"{self.step.value} mm"))
        self.feed.on_update(lambda event: self._shared_changed(event, "the feed", f"{self.feed.value:g} mm/min"))
        for axis in AXES:
            for sign in ("+", "-"):
                label = f"{sign}{axis}"
                what = {"+Z": "up, away from the object", "-Z": "down, into the object"}.get(label, label)
                button = gui.add_button(label, hint=f"{what} (key {KEY_NAMES[label]}): tap for a step, hold to jog")
                button.on_hold(self._hold_callback(label), callback_hz=HOLD_HZ)
                button.on_click(self._release_callback(label))
                self.moving_controls.append(button)
        gui.add_html(keyboard_html())
        if state.measures_force():
            self.contact = gui.add_number("Contact force (N)", initial_value=DEFAULT_CONTACT_FORCE_N, min=0.01,
                                          max=0.9 * DEFAULT_MAX_FORCE_N, step=0.05)
        else:
            self.contact = gui.add_number("Contact deviation (levels)", initial_value=DEFAULT_CONTACT_DEVIATION,
                                          min=1.0, max=100.0, step=1.0)
        lower = gui.add_button("Lower until contact", icon="arrow-bar-to-down",
                               hint="move down slowly until the contact test says touching, then stop (STOP halts it)")
        lower.on_click(lambda _: self._lower())
        self.stopped_note = gui.add_markdown("", visible=False)
        limits = state.limits
        here = state.sample().position_mm
        start = here if here is not None else (state.start_mm if state.start_mm is not None else limits.clip(np.zeros(3)))
        # No min/max on the fields: the browser would clamp a typed 50 to the edge and the
        # server would go there; the server refuses a target outside the box instead.
        self.target = gui.add_vector3("Target (mm)", _rounded(start), step=0.001,
                                      hint="starts at, and follows while idle, where the stage is")
        self._target_synced = self.target.value
        go = gui.add_button("Go to", icon="target")
        go.on_click(lambda _: state.post_move_to(self.target.value))
        home = gui.add_button("Home", icon="home", hint="lift to the top, then go above the object's start")
        home.on_click(lambda _: state.post_home())
        self.moving_controls += [lower, go]
        self.home = home  # off while Locked or in Fault; on in an Alarm, where GRBL's $H is the other way out
        gui.add_markdown(f"<small>Travel: x {limits.x_mm}, y {limits.y_mm}, z {limits.z_mm} mm; a step past "
                         "the edge stops at the edge; a target outside the box is refused. Every manual move stops "
                         "at the contact guard's force limit (or image limit).</small>")

    # -- GUI callbacks: record and post, never block (they run on viser's event loop) ----------
    def _hold_callback(self, label: str):
        async def on_hold(event) -> None:
            if not self.wire.carries(event.client_id):  # else this tab's presses come by the wire
                self.presses.hold((event.client_id, label), time.monotonic())
        return on_hold

    def _release_callback(self, label: str):
        async def on_release(event) -> None:
            if not self.wire.carries(event.client_id):
                self.presses.release((event.client_id, label))
        return on_release

    def connect(self, client) -> None:
        """A new browser tab (a viser ClientHandle): give it the jog wire's page script and token."""
        client.gui.add_html(self.wire.page_html(client.client_id))

    def disconnect(self, client_id: int) -> None:
        """A tab's connection closed: its jogs stop now."""
        self.wire.client_gone(client_id)
        self.presses.drop(client_id)

    def _direction(self, key: tuple) -> tuple[int, int]:
        label = key[-1]
        return AXES[label[1]], (1 if label[0] == "+" else -1)

    def _start_jog(self, key: tuple) -> Jog:
        axis, direction = self._direction(key)
        return self.state.post_jog(axis, direction, float(self.feed.value))

    def _step(self, key: tuple) -> None:
        axis, direction = self._direction(key)
        delta = np.zeros(3)
        delta[axis] = direction * float(self.step.value)
        self.state.post_move_by(delta)

    def _lower(self) -> None:
        value = float(self.contact.value)  # newtons where the rig has a load cell, else levels
        feed = min(float(self.feed.value), PROBE_FEED_MM_MIN)
        self.state.post_lower_until_contact(force_n=value, deviation_levels=value, feed_mm_min=feed)

    # -- render thread --------------------------------------------------------------------
    def update(self, sample: Sample) -> None:
        now = time.monotonic()
        if now - self._last_readout_s < 0.1:
            return
        self._last_readout_s = now
        self.show_machine(self.state.machine(sample))
        self._follow(sample)
        text = format_position(sample.position_mm, sample.stage_state)
        if text != self._readout_text:
            self._readout_text = text
            self.readout.content = text

    def _shared_changed(self, event, what: str, value: str) -> None:
        """A tab changed a setting every tab shares: tell the others (a change by the server is not news;
        a slider dragged through many values is announced once per ``SHARED_NOTICE_S``)."""
        now = time.monotonic()
        if event.client_id is None or now - self._shared_noticed.get(what, -math.inf) < SHARED_NOTICE_S:
            return
        self._shared_noticed[what] = now
        self.state.notify("Shared setting changed", f"another tab set {what} to {value}; every tab's jogs use it",
                          "info", skip_client=event.client_id)

    def show_clients(self, count: int) -> None:
        """How many browser tabs are connected (the app calls this as they come and go)."""
        self.clients.content = clients_text(count)

    def _follow(self, sample: Sample) -> None:
        """The go-to fields follow the stage while it is idle and has moved since they were last set
        (a value typed into them stays until the stage moves)."""
        if not hasattr(self, "target") or sample.position_mm is None or self.machine.name != "Idle":
            return
        here = _rounded(sample.position_mm)
        if here != self._target_synced:
            self._target_synced = here
            self.target.value = here

    def show_machine(self, machine: MachineState) -> None:
        """The badge, and the moving controls enabled or disabled to match (only what changed is sent)."""
        content = badge_html(machine, self.state.stops.entries)
        if content != self._badge_html:
            self._badge_html = content
            self.badge.content = content
        if machine.stopped != self.machine.stopped or machine.sentence() != self.machine.sentence():
            for control in self.moving_controls:
                control.disabled = machine.stopped
            if hasattr(self, "home"):
                self.home.disabled = machine.stopped and machine.name != "Alarm"
            if hasattr(self, "stopped_note"):  # the Jog tab is built
                self.stopped_note.content = (f"**Jog and Go to are off**: {machine.sentence()}" if machine.stopped
                                             else "")
                self.stopped_note.visible = machine.stopped
        self.machine = machine
