"""GRBL 1.1 procedures over a :class:`~tactile_studio.rig.grbl_link.GrblLink`: connecting
without a needless reset, halting without losing the position, and the soft reset.

- :func:`handshake`: ``?`` first. A board that keeps running when the port opens (most
  USB-serial chips, network bridges) answers at once, and the connection costs a few round
  trips; one that reboots on open (an Arduino's DTR reset) answers once it has booted; only a
  board that stays quiet for ``boot_wait_s`` is soft-reset.
- :func:`halt`: feed hold ``!``, then status reports until the machine is at rest, with a
  deadline from its speed and ``$120-$122``; a jog is cancelled by the hold itself, a held
  G-code motion is dropped by a soft reset at rest. Only a machine still moving after its
  deadline is reset in motion (GRBL then raises ALARM:3, and says so).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from tactile_studio.errors import (
    DeviceProtocolError,
    DeviceTimeoutError,
    StageAlarmError,
    StageCommandError,
    TactileStudioError,
)
from tactile_studio.rig import grbl_protocol as gp
from tactile_studio.rig.grbl_link import GrblLink

log = logging.getLogger(__name__)

PROBE_S = 0.05  # while a board is silent, '?' is sent again this often
MIN_PROBE_S = 0.25  # probe at least this long before a soft reset wakes a quiet board
STOP_POLL_S = 0.02  # status polling while a stop decelerates


@dataclass(frozen=True)
class Connected:
    """How a connection came up."""

    banner: gp.Banner  # from the welcome message, or from ``$I`` where there was none
    status: gp.StatusReport  # the first report at rest
    rebooted: bool  # the board started while we connected (power-up state: an Arduino's DTR reset)
    reset_sent: bool  # a soft reset was needed (a quiet board, or one held in Hold/Sleep/Check)
    how: str  # one line for ``stage status``
    seconds: float
    orphan: str | None = None  # a motion nobody drove was found and halted (the stage starts locked)


@dataclass(frozen=True)
class Halted:
    """What :func:`halt` did."""

    how: str  # one sentence for the lock reason and the log
    reset: bool  # a soft reset was sent
    at_rest: bool  # the machine came to rest before any reset: the position is kept


def label(status: gp.StatusReport) -> str:
    return status.state if status.substate is None else f"{status.state}:{status.substate}"


def soft_reset(link: GrblLink, timeout_s: float) -> gp.Banner | None:
    """0x18, then the banner (None if none came within ``timeout_s``)."""
    with link.cv:
        seq0 = link.banner_seq
    link.write(gp.SOFT_RESET)
    return link.wait_banner(seq0, timeout_s)


def _probe(link: GrblLink, timeout_s: float) -> gp.StatusReport | None:
    with link.cv:
        seq0 = link.status_seq
    link.write(gp.STATUS_QUERY)
    try:
        link.wait(lambda: link.status_seq > seq0, timeout_s, "status report")
    except DeviceTimeoutError:
        return None
    return link.status


def _check_firmware(link: GrblLink) -> None:
    with link.cv:
        banner, garbage = link.banner, list(link.garbage)
    if banner is not None and not banner.supports_jogging:
        raise DeviceProtocolError(f"{link.port} runs {banner.text!r}; jogging needs GRBL 1.1 or newer")
    if any(line.startswith("<") and "," in line.split("|")[0] for line in garbage):
        raise DeviceProtocolError(f"{link.port} answers '?' in the GRBL 0.9 format ({garbage[0]!r}); "
                                  "jogging needs GRBL 1.1 or newer")


def _no_answer(link: GrblLink, timeout_s: float, baud: int) -> TactileStudioError:
    with link.cv:
        garbage = list(link.garbage[:3])
    if garbage:
        return DeviceProtocolError(
            f"{link.port} answered, but not as GRBL (no status report or 'Grbl 1.1' banner); first lines: "
            f"{garbage!r}. Is the baud rate ({baud}) right, and is this the CNC board?"
        )
    return DeviceTimeoutError(f"no answer from {link.port} within {timeout_s:g} s: is it a GRBL board and is it powered?")


def _build_info(link: GrblLink, timeout_s: float) -> gp.Banner:
    """The version from ``$I`` when GRBL printed no banner (it did not reboot)."""
    try:
        link.command("$I", timeout_s)
    except StageCommandError as exc:  # a variant without $I: its '|' status format is GRBL 1.1's
        log.info("GRBL %s: no build info (%s)", link.port, exc)
        return gp.Banner("Grbl", 1, 1, "", "GRBL 1.1-compatible (no $I)")
    with link.cv:
        lines = [v for v in link.feedback if v.startswith("VER:")]
    banner = gp.build_info_banner(lines[-1]) if lines else None
    return banner or gp.Banner("Grbl", 1, 1, "", "GRBL 1.1-compatible (no version in $I)")


def handshake(link: GrblLink, *, connect_timeout_s: float, boot_wait_s: float, command_timeout_s: float,
              baud: int) -> Connected:
    """Bring a freshly opened link to a known state: a status at rest, the firmware, ``$$``.

    Nothing is set moving. A machine found moving (nobody drives it: this link holds the
    port) is halted as :func:`halt` does, and :attr:`Connected.orphan` says so.

    Raises:
        DeviceTimeoutError: no answer at all.
        DeviceProtocolError: an answer, but not from GRBL 1.1.
    """
    t0 = time.monotonic()
    deadline = t0 + connect_timeout_s
    reset_at = t0 + max(boot_wait_s, MIN_PROBE_S)
    reset_sent = False
    status = None
    while status is None:
        status = _probe(link, PROBE_S)
        _check_firmware(link)
        now = time.monotonic()
        if status is None and now >= deadline:
            raise _no_answer(link, connect_timeout_s, baud)
        if status is None and not reset_sent and now >= reset_at and link.banner_seq == 0:
            log.info("GRBL %s: quiet for %.2f s; soft reset", link.port, now - t0)
            link.write(gp.SOFT_RESET)  # a board in a critical alarm answers nothing else
            reset_sent = True
    rebooted = link.banner_seq > 0 and not reset_sent
    orphan = None
    if gp.is_moving(status):  # nobody drives it (we hold the port): a jog or job left by a program that died
        done = halt(link, settings={}, homing=False, slack_s=command_timeout_s, command_timeout_s=command_timeout_s)
        orphan = (f"the machine was moving ({label(status)}) when this connection opened, with no program driving "
                  f"it: {done.how}")
        log.warning("GRBL %s: %s", link.port, orphan)
        reset_sent = reset_sent or done.reset
        status = link.query_status(command_timeout_s)
    if status.state in ("Hold", "Sleep", "Check"):  # at rest, but only a reset lets it take commands again
        log.info("GRBL %s is in %s: soft reset (at rest: the position is kept)", link.port, label(status))
        if soft_reset(link, command_timeout_s) is None:
            raise DeviceTimeoutError(f"no banner from {link.port} after a soft reset")
        reset_sent = True
        status = link.query_status(command_timeout_s)
    _check_firmware(link)
    banner = link.banner or _build_info(link, command_timeout_s)
    if not banner.supports_jogging:
        raise DeviceProtocolError(f"{link.port} runs {banner.text!r}; jogging needs GRBL 1.1 or newer")
    link.command("$$", command_timeout_s)
    for _ in range(30):  # WPos reports carry the WCO offset only every 10-30 reports
        with link.cv:
            known = link.raw_pos is not None
        if known:
            break
        status = link.query_status(command_timeout_s)
    else:
        raise DeviceProtocolError("GRBL reports work positions without an offset (WCO); set $10=1 for MPos")
    seconds = time.monotonic() - t0
    took = f"{seconds * 1000:.0f} ms"
    if reset_sent:
        how = f"soft reset (a quiet or held board), {took}"
    elif rebooted:
        how = f"the board rebooted on open (banner), {took}"
    else:
        how = f"answered '?' at once (no reset), {took}"
    log.info("connected to %s on %s: %s", banner.text, link.port, how)
    return Connected(banner, status, rebooted, reset_sent, how, seconds, orphan)


def halt(link: GrblLink, *, settings: dict[int, float], homing: bool, slack_s: float,
         command_timeout_s: float) -> Halted:
    """Feed hold, then wait until GRBL is at rest; reset only where that is needed.

    The deadline is the time to decelerate from the reported speed at the lowest
    ``$120-$122`` (times 1.5), plus ``slack_s``. Raises only when the port is lost.
    """
    link.write(gp.FEED_HOLD)
    if homing:  # GRBL ignores '!' and '?' while homing: only a reset stops it
        soft_reset(link, slack_s)
        return Halted("homing was running, and only a reset stops it (ALARM:6): home() again", True, False)
    with link.cv:
        critical, alarm = link.critical, link.alarm
    if critical:
        return Halted(f"the machine was already halted by ALARM:{alarm}", False, True)
    try:
        status = link.query_status(min(command_timeout_s, 0.5))
    except (DeviceTimeoutError, StageAlarmError):
        with link.cv:
            critical, alarm = link.critical, link.alarm
        if critical:
            return Halted(f"the machine was already halted by ALARM:{alarm}", False, True)
        soft_reset(link, slack_s)
        return Halted("GRBL did not answer after the feed hold, so it was reset (the position may be lost)",
                      True, False)
    t_stop = gp.stop_time_s(status.feed, settings)
    t0 = time.monotonic()
    deadline = t0 + 1.5 * t_stop + slack_s
    cancel_at = t0 + 1.5 * t_stop + 0.1  # a jog still running after its ramp: cancel it outright
    previous, cancelled = None, False
    while gp.is_moving(status) or previous is None or label(previous) != label(status):
        # at rest in two reports in a row: the first after '!' may have been made before GRBL read it
        now = time.monotonic()
        if gp.is_moving(status) and now >= deadline:
            soft_reset(link, slack_s)
            return Halted(f"the machine was still {label(status)} {now - t0:.1f} s after the feed hold (its "
                          f"$120-$122 ramp should take {t_stop:.2f} s), so it was reset in motion: expect ALARM:3",
                          True, False)
        if status.state == "Jog" and now >= cancel_at and not cancelled:
            link.write(gp.JOG_CANCEL)
            cancelled = True
        previous = status
        link.pause(STOP_POLL_S)
        try:
            status = link.query_status(command_timeout_s)
        except (DeviceTimeoutError, StageAlarmError):
            with link.cv:
                critical, alarm = link.critical, link.alarm
            if critical:  # a limit switch hit while it decelerated
                return Halted(f"the machine was halted by ALARM:{alarm} while it decelerated", False, False)
            soft_reset(link, slack_s)
            return Halted("GRBL stopped answering while it decelerated, so it was reset (the position may be lost)",
                          True, False)
    if status.state == "Hold":  # Hold:0: the rest of a motion waits for '~' (or the cycle-start button)
        if soft_reset(link, slack_s) is None:
            log.error("GRBL %s: no banner after the soft reset that clears the hold", link.port)
        return Halted("the feed hold brought the machine to rest (Hold:0), then a soft reset at rest dropped the held "
                      "motion (the position is kept)", True, True)
    if status.state == "Idle":
        return Halted("the feed hold brought the machine to rest (no reset needed: the position is kept)", False, True)
    return Halted(f"the machine is at rest in {label(status)}", False, True)
