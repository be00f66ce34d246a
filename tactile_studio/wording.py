"""The driver's remedies in the words of the interface that shows them (a leaf).

The rig speaks to programmers: "call unlock() first", "home() when you can". A person in
the studio presses a button and a person at a shell runs a command, so each face
translates the driver's text before showing it: :func:`for_studio` ("press Unlock") and
:func:`for_cli` ("run `tactile-studio stage --rig rig.toml unlock`"). The exceptions keep
their API phrasing; only what a person reads changes.
"""

from __future__ import annotations

import re
from collections.abc import Callable

# The driver's verbs: method name -> the studio's button for it.
BUTTONS = {"unlock": "Unlock", "home": "Home", "stop": "STOP", "cancel_jog": "release the jog button"}
_CALL = r"(?:call |reconnect with )?\b(unlock|home|stop|cancel_jog)\(\)"
# Phrasings whose grammar a plain substitution would break: (pattern, template); the template's
# {0}, {1} are the remedies for the calls the pattern matched, in order.
_PHRASES = (
    (re.compile(r"\b(unlock|home)\(\) resets it first"), "{0}: that resets it first"),
    (re.compile(r"until \b(unlock|home)\(\)"), "until you {0}"),
    (re.compile(r"\b(unlock|home)\(\), or \b(unlock|home)\(\)"), "{0}, or {1}"),
    (re.compile(r"\b(unlock|home)\(\) or \b(unlock|home)\(\)"), "{0} or {1}"),
)
STAGE_CALL = re.compile(r"\b(?:unlock|home|stop|cancel_jog)\(\)")  # what must never reach a person (tests look for it)


# A lock reason says who stopped the machine, not what to do: "stopped by stop()", "stop() halted it".
_STOPPED_BY = re.compile(r"stopped by stop\(\)")
_STOP_HALTED = re.compile(r"\bstop\(\) halted")


def _translate(text: str, remedy: Callable[[str], str], *, stopped_by: str, halted_by: str) -> str:
    text = _STOPPED_BY.sub(stopped_by, text)
    text = _STOP_HALTED.sub(f"{halted_by} halted", text)
    for pattern, template in _PHRASES:
        text = pattern.sub(lambda m, t=template: t.format(*(remedy(g) for g in m.groups())), text)
    return re.sub(_CALL, lambda m: remedy(m.group(1)), text)


def for_studio(text: str) -> str:
    """``text`` with every driver call turned into the studio button that does it ("press Unlock")."""
    def press(name: str) -> str:
        button = BUTTONS[name]
        return button if name == "cancel_jog" else f"press {button}"
    return _translate(text, press, stopped_by="stopped by STOP", halted_by="STOP")


def cli_command(action: str, rig: str | None = None) -> str:
    """The shell command for a stage action: ``tactile-studio stage --rig rig.toml unlock``."""
    return f"tactile-studio stage --rig {rig} {action}" if rig else f"tactile-studio stage {action}"


def for_cli(text: str, rig: str | None = None) -> str:
    """``text`` with every driver call turned into the shell command that does it (run `...`)."""
    def command(name: str) -> str:
        if name == "cancel_jog":
            return "press Ctrl-C"
        if name == "stop":
            return f"run `{cli_command('stop', rig)}`"
        return f"run `{cli_command(name, rig)}`"
    return _translate(text, command, stopped_by="stopped (STOP, Ctrl-C or `tactile-studio stage stop`)",
                      halted_by="a stop")
