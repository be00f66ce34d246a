"""The machine's state as one value the whole studio reads: the badge, the controls, the messages.

A CNC sender (cncjs, UGS) shows the controller's state in one coloured word; the studio
does the same with :class:`MachineState`, computed by :func:`machine_state` from what the
rig reports (``idle | moving | locked | fault | lent``, GRBL's own state and lock reason
where the stage is a GRBL board) and what the studio itself is doing (the motion worker's
command, the job that holds the hardware, a STOP on its way). No widgets here: the jog
panel draws it (:func:`badge_html`) and enables or disables its controls from it.

States, as a user reads them:

======  ===========================================================  =====================
Idle    nothing moves; every control works
Jog     a manual jog, step or "lower until contact" is moving it
Run     a go-to, homing, or a job has the machine
Hold    STOP is halting it (a feed hold ramping down)
Alarm   the controller raised an alarm (a limit switch, a reset)     press Unlock (or Home)
Locked  STOP was pressed, or a move was stopped short                press Unlock
Fault   the rig is disconnected (a lost port, a job's reopen failed)  press Unlock (reconnects)
======  ===========================================================  =====================
"""

from __future__ import annotations

import html
import re
import time
from collections import deque
from dataclasses import dataclass

from tactile_studio.wording import for_studio

STATES = ("Idle", "Jog", "Run", "Hold", "Alarm", "Locked", "Fault")
COLOURS = {"Idle": "#2b8a3e", "Jog": "#1971c2", "Run": "#1971c2", "Hold": "#e8590c", "Alarm": "#c92a2a",
           "Locked": "#c92a2a", "Fault": "#862e9c"}
STOPPED_STATES = ("Alarm", "Locked", "Fault")  # jog, go-to and lower are disabled in these (home: not in Alarm)
BADGE_ID = "tactile-machine-state"
HISTORY_LENGTH = 5
JOG_KINDS = ("jog", "move_by", "lower")  # the motion worker's commands that are jogs


@dataclass(frozen=True)
class MachineState:
    """What the machine is doing, in one word and a line of plain words.

    Attributes:
        name: one of :data:`STATES`.
        detail: what it does, or why it stopped (plain words, the studio's remedies).
        remedy: the one action that lifts a stopped state ("press Unlock"); "" otherwise.
    """

    name: str
    detail: str = ""
    remedy: str = ""

    @property
    def stopped(self) -> bool:
        """Moves are refused until the remedy: jog and go-to controls are disabled."""
        return self.name in STOPPED_STATES

    def sentence(self) -> str:
        """``Locked: STOP was pressed. Press Unlock to move again.``"""
        text = self.name
        if self.detail:
            text += f": {self.detail}"
        if self.remedy:
            text += f". {self.remedy[0].upper()}{self.remedy[1:]}"
        return text


def plain_alarm(reason: str) -> str:
    """GRBL's ``ALARM:1: hard limit...`` as ``alarm 1: hard limit...``, remedies in the studio's words
    (GRBL's ``$X`` is the Unlock button, ``$H`` the Home button)."""
    text = re.sub(r"ALARM:(\d+):?", r"alarm \1:", reason)
    text = re.sub(r"\$X\b", "Unlock", re.sub(r"\$H\b", "Home", text))
    return for_studio(text)


def machine_state(stage_state: str, *, activity: str | None = None, owner: str | None = None,
                  lock_reason: str | None = None, controller: str | None = None, fault: str | None = None,
                  stop_reason: str | None = None, halting: bool = False) -> MachineState:
    """The badge's state from the rig and the studio.

    Args:
        stage_state: the stage's (or the studio's) state: idle, moving, locked, fault or lent.
        activity: the motion worker's running command (jog, move_by, move_to, lower, home, unlock), or None.
        owner: who holds the hardware lock ("jog", a job's name), or None.
        lock_reason: the driver's reason for a lock (GRBL: the alarm), or None.
        controller: the controller's own state word (GRBL's ``Hold``, ``Alarm``...), or None.
        fault: why the rig is disconnected, or None.
        stop_reason: what the studio knows stopped the stage (STOP pressed, a move stopped short).
        halting: STOP is running (the stage is ramping down).
    """
    job = owner if owner not in (None, "jog") else None
    if stage_state == "fault":
        return MachineState("Fault", f"the rig is disconnected ({for_studio(fault)})" if fault else
                            "the rig is disconnected", "press Unlock to reconnect")
    if halting or ((controller or "").startswith("Hold") and stage_state != "locked"):
        return MachineState("Hold", "STOP is halting the stage" if halting else "feed hold: the machine is halting")
    if stage_state == "locked":
        alarm = controller == "Alarm" or "ALARM" in (lock_reason or "")
        reason = plain_alarm(lock_reason) if lock_reason else (stop_reason or "the stage was stopped")
        return MachineState("Alarm" if alarm else "Locked", reason, "press Unlock to move again")
    if stage_state == "lent":
        return MachineState("Run", f"the job {job} has the machine" if job else "a job has the machine")
    if job is not None:
        return MachineState("Run", f"the job {job} is running")
    if stage_state == "moving" or activity is not None:
        if activity in JOG_KINDS:
            return MachineState("Jog", "lowering until contact" if activity == "lower" else "jogging")
        if activity == "home":
            return MachineState("Run", "homing")
        if activity == "move_to":
            return MachineState("Run", "going to the target")
        if stage_state == "moving":
            return MachineState("Run", "moving")
    return MachineState("Idle")


class StopHistory:
    """The last few alarms, stops and faults, newest first, each with its wall-clock time."""

    def __init__(self, length: int = HISTORY_LENGTH):
        self._entries: deque[str] = deque(maxlen=length)
        self._last: MachineState | None = None

    def observe(self, state: MachineState, now_s: float | None = None) -> bool:
        """Record ``state`` if it newly stopped the machine (or stopped it for a new reason); True if recorded."""
        previous, self._last = self._last, state
        if not state.stopped:
            return False
        if previous is not None and previous.name == state.name and previous.detail == state.detail:
            return False
        stamp = time.strftime("%H:%M:%S", time.localtime(time.time() if now_s is None else now_s))
        self._entries.appendleft(f"{stamp} {state.name}: {state.detail}")
        return True

    @property
    def entries(self) -> list[str]:
        return list(self._entries)


def badge_html(state: MachineState, history: list[str]) -> str:
    """The badge (a coloured word), its line of plain words, and the recent stops below it."""
    colour = COLOURS[state.name]
    words = html.escape(state.sentence().removeprefix(state.name).removeprefix(": "))
    items = "".join(f"<li>{html.escape(e)}</li>" for e in history)
    recent = (f'<details style="margin-top: 0.25em"><summary>Recent stops and alarms ({len(history)})</summary>'
              f'<ul style="margin: 0.25em 0; padding-left: 1.2em">{items}</ul></details>') if history else ""
    return (f'<div id="{BADGE_ID}" data-state="{state.name}" style="padding: 0 0.75em 0.5em; font-size: 0.9em; '
            'overflow-wrap: anywhere">'
            f'<span class="tactile-badge" style="display: inline-block; background: {colour}; color: white; '
            'font-weight: 700; border-radius: 4px; padding: 2px 10px; margin-right: 0.5em; letter-spacing: 0.04em">'
            f'{state.name}</span><span class="tactile-badge-words">{words}</span>{recent}</div>')
