"""GRBL 1.1 wire protocol: message parsing, command formatting, code tables, timing.

Pure functions and tables only (no I/O), so the driver in :mod:`tactile_studio.rig.grbl`
and the tests share one reading of the GRBL 1.1 interface documents
(gnea/grbl ``doc/markdown/interface.md``, ``jogging.md``, ``commands.md``, ``settings.md``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

# Real-time commands: single bytes, never part of a line, acted on at once.
STATUS_QUERY = b"?"
FEED_HOLD = b"!"
CYCLE_START = b"~"
SOFT_RESET = b"\x18"
JOG_CANCEL = b"\x85"

# The paper ran its bench at about 1.5 Hz; a 6 mm step must fit in about 0.6 s of motion
# so that imaging and planning fit in the rest of the ~0.67 s period.
PAPER_STEP_MM = 6.0
PAPER_STEP_TIME_S = 0.6

INCH_MM = 25.4

# error:N, from the GRBL 1.1 error code table (shortened wording).
ERROR_CODES: dict[int, str] = {
    1: "G-code words consist of a letter and a value; the letter was not found",
    2: "a numeric value is missing or its format is not valid",
    3: "the '$' system command was not recognised or is not supported",
    4: "a negative value was given where a positive one is expected",
    5: "the homing cycle is not enabled in the settings ($22)",
    6: "the minimum step pulse time must be greater than 3 us",
    7: "EEPROM read failed; settings were reset and restored to default values",
    8: "this '$' command needs GRBL to be idle",
    9: "G-code is locked out during the alarm or jog state",
    10: "soft limits cannot be enabled without homing also enabled",
    11: "too many characters in the line; it was not executed",
    12: "a '$' setting value exceeds the maximum supported step rate",
    13: "the safety door was detected as open",
    14: "build info or startup line exceeds the EEPROM line length",
    15: "the jog target exceeds the machine travel ($20 soft limits); the jog was ignored",
    16: "the jog command has no '=' or contains prohibited G-code",
    17: "laser mode requires PWM output",
    20: "unsupported or invalid G-code command in the block",
    21: "more than one G-code command from the same modal group in the block",
    22: "the feed rate has not been set or is undefined",
    23: "the G-code command requires an integer value",
    24: "two G-code commands that both need the XYZ axis words were found in the block",
    25: "a G-code word was repeated in the block",
    26: "the G-code command needs XYZ axis words but none were found",
    27: "the N line number is not within 1 - 9,999,999",
    28: "the G-code command is missing a required P or L value word",
    29: "GRBL supports the six work coordinate systems G54-G59 only",
    30: "G53 needs a G0 seek or G1 feed motion mode",
    31: "unused axis words were found while G80 motion mode cancel is active",
    32: "a G2/G3 arc has no XYZ axis words in the selected plane",
    33: "the motion command has an invalid target",
    34: "the G2/G3 arc radius definition gives a mathematical error",
    35: "the G2/G3 arc offset definition is missing the IJK word in the selected plane",
    36: "unused, leftover G-code words in the block",
    37: "G43.1 tool length offset applied to an axis other than its configured axis",
    38: "the tool number is greater than the maximum supported value",
}

# ALARM:N, from the GRBL 1.1 alarm code table (doc/csv/alarm_codes_en_US.csv, shortened), with
# what GRBL 1.1 then needs: 1 and 2 are critical ("[MSG:Reset to continue]", interface.md).
ALARM_CODES: dict[int, str] = {
    1: "hard limit triggered; machine position is likely lost due to the sudden halt, re-homing is highly "
       "recommended (GRBL halts until a reset, then $X or $H)",
    2: "soft limit: a G-code motion target exceeds the machine travel; machine position retained (GRBL halts "
       "until a reset; after it the alarm may be safely unlocked)",
    3: "reset while in motion; machine position is likely lost due to the sudden halt, re-homing is highly "
       "recommended",
    4: "probe fail: the probe is not in the expected initial state before the probe cycle",
    5: "probe fail: the probe did not contact the workpiece within the programmed travel",
    6: "homing fail: the active homing cycle was reset",
    7: "homing fail: the safety door was opened during the homing cycle",
    8: "homing fail: the pull-off travel did not clear the limit switch; increase the pull-off ($27) or check "
       "the wiring",
    9: "homing fail: no limit switch found within the search distance; increase the max travel ($130-$132), "
       "decrease the pull-off ($27), or check the wiring",
    10: "homing fail: the second switch of a dual axis did not trigger within the search distance after the first",
}
# GRBL 1.1 halts on these until a soft reset: no status reports, every line ignored (interface.md:
# "Only hard or soft limit errors send this message immediately after the ALARM:x code").
ALARM_CRITICAL = frozenset({1, 2})
ALARM_POSITION_LOST = frozenset({1, 3})  # the steps stopped dead: the position may be off
ALARM_HOMING_FAILED = frozenset({6, 7, 8, 9, 10})  # these, and 3, come with GRBL's own reset (a banner follows)
MSG_RESET_TO_CONTINUE = "Reset to continue"

# The $$ settings this driver reads, with units (settings.md).
SETTING_NAMES: dict[int, str] = {
    10: "status report mask",
    13: "report inches (bool)",
    20: "soft limits enable (bool)",
    21: "hard limits enable (bool)",
    22: "homing cycle enable (bool)",
    27: "homing pull-off, mm",
    110: "X max rate, mm/min",
    111: "Y max rate, mm/min",
    112: "Z max rate, mm/min",
    120: "X acceleration, mm/s^2",
    121: "Y acceleration, mm/s^2",
    122: "Z acceleration, mm/s^2",
    130: "X max travel, mm",
    131: "Y max travel, mm",
    132: "Z max travel, mm",
}

MACHINE_STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")

_BANNER = re.compile(r"^(Grbl|GrblHAL|grblHAL)\s+(\d+)\.(\d+)([a-zA-Z]?)\b(.*)$")
_SETTING = re.compile(r"^\$(\d+)=(.*)$")


def unlock_note(code: int | None) -> str | None:
    """What to tell the user when an ``ALARM:code`` is unlocked; None where nothing was lost."""
    if code in ALARM_POSITION_LOST:
        return f"the position may be lost after ALARM:{code}; home() when you can"
    if code in ALARM_HOMING_FAILED:
        return f"homing did not finish (ALARM:{code}); the machine is not homed, positions may be off"
    return None


def error_text(code: int) -> str:
    """The documented meaning of ``error:code``."""
    return ERROR_CODES.get(code, "unknown error code (not in the GRBL 1.1 table)")


def alarm_text(code: int) -> str:
    """The documented meaning of ``ALARM:code``."""
    return ALARM_CODES.get(code, "unknown alarm code (not in the GRBL 1.1 table)")


@dataclass(frozen=True)
class Banner:
    """The welcome message GRBL prints on start-up and after every reset."""

    firmware: str  # "Grbl", "GrblHAL" (FluidNC announces itself as "Grbl 3.x [FluidNC ...]")
    major: int
    minor: int
    letter: str
    text: str

    @property
    def supports_jogging(self) -> bool:
        """``$J=`` and jog cancel arrived in GRBL 1.1; later majors (FluidNC 3.x) keep them."""
        return (self.major, self.minor) >= (1, 1)


@dataclass(frozen=True)
class StatusReport:
    """One ``<...>`` real-time status report.

    Positions are as reported (mm or inches, depending on ``$13``); ``mpos`` or ``wpos``
    is set depending on ``$10``, and ``wco`` only in some reports.
    """

    state: str  # one of MACHINE_STATES
    substate: int | None
    mpos: tuple[float, float, float] | None
    wpos: tuple[float, float, float] | None
    wco: tuple[float, float, float] | None
    feed: float | None
    fields: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Message:
    """A line from GRBL, sorted by kind.

    Kinds: ``ok``, ``error`` (code), ``alarm`` (code), ``status`` (status), ``banner``
    (banner), ``setting`` (code, value), ``msg`` (text of ``[MSG:...]``), ``feedback``
    (other ``[...]``), ``startup`` (``>line:ok``), ``empty``, ``unknown``.
    """

    kind: str
    raw: str
    code: int | None = None
    value: str | None = None
    status: StatusReport | None = None
    banner: Banner | None = None


def _vector(text: str) -> tuple[float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) < 3 or not all(math.isfinite(v) for v in parts[:3]):
        raise ValueError(f"expected at least three finite numbers, got {text!r}")
    return parts[0], parts[1], parts[2]


def parse_status(text: str) -> StatusReport:
    """Parse ``<Idle|MPos:0.000,0.000,0.000|FS:0,0>``; ValueError if it is not one."""
    if not (text.startswith("<") and text.endswith(">")):
        raise ValueError(f"not a status report: {text!r}")
    parts = text[1:-1].split("|")
    state, _, sub = parts[0].partition(":")
    if state not in MACHINE_STATES:
        raise ValueError(f"unknown machine state {state!r} in {text!r}")
    fields: dict[str, str] = {}
    # GRBL 0.9 used commas between fields; 1.1 uses pipes. Only 1.1 is accepted.
    for part in parts[1:]:
        key, sep, value = part.partition(":")
        if not sep:
            raise ValueError(f"malformed status field {part!r} in {text!r}")
        fields[key] = value
    mpos = _vector(fields["MPos"]) if "MPos" in fields else None
    wpos = _vector(fields["WPos"]) if "WPos" in fields else None
    if mpos is None and wpos is None:
        raise ValueError(f"status report without a position: {text!r}")
    wco = _vector(fields["WCO"]) if "WCO" in fields else None
    feed_text = fields.get("FS", fields.get("F"))
    feed = float(feed_text.split(",")[0]) if feed_text else None
    return StatusReport(
        state=state,
        substate=int(sub) if sub else None,
        mpos=mpos,
        wpos=wpos,
        wco=wco,
        feed=feed,
        fields=fields,
    )


_BUILD_VERSION = re.compile(r"^VER:\s*(?:(Grbl|GrblHAL|grblHAL)\s+)?(\d+)\.(\d+)([a-zA-Z]?)")


def build_info_banner(value: str) -> Banner | None:
    """The firmware version from ``$I``'s ``[VER:1.1h.20190830:]`` (the value inside the brackets).

    Used when GRBL answered ``?`` at once and printed no welcome message (it did not reboot).
    """
    match = _BUILD_VERSION.match(value.strip())
    if not match:
        return None
    name, major, minor, letter = match.groups()
    return Banner(firmware=name or "Grbl", major=int(major), minor=int(minor), letter=letter,
                  text=f"Grbl {major}.{minor}{letter} ({value.strip()})")


def parse_line(line: str) -> Message:
    """Sort one line from GRBL (without its line ending) into a :class:`Message`."""
    text = line.strip()
    if not text:
        return Message("empty", line)
    if text == "ok":
        return Message("ok", line)
    try:
        if text.startswith("error:"):
            return Message("error", line, code=int(text[6:]))
        if text.startswith("ALARM:"):
            return Message("alarm", line, code=int(text[6:]))
        if text.startswith("<"):
            return Message("status", line, status=parse_status(text))
        match = _SETTING.match(text)
        if match:
            return Message("setting", line, code=int(match.group(1)), value=match.group(2).strip())
        if text.startswith("$") and "=" in text:  # $Nx=line startup blocks, vendor settings
            return Message("feedback", line, value=text)
    except ValueError:
        return Message("unknown", line)
    if text.startswith("[MSG:") and text.endswith("]"):
        return Message("msg", line, value=text[5:-1])
    if text.startswith("[") and text.endswith("]"):
        return Message("feedback", line, value=text[1:-1])
    if text.startswith(">"):
        return Message("startup", line, value=text[1:])
    match = _BANNER.match(text)
    if match:
        name, major, minor, letter, _ = match.groups()
        banner = Banner(firmware=name, major=int(major), minor=int(minor), letter=letter, text=text)
        return Message("banner", line, banner=banner)
    return Message("unknown", line)


def format_mm(value: float) -> str:
    """A coordinate as GRBL reads it: three decimals, no exponent, no ``-0.000``."""
    text = f"{value:.3f}"
    return "0.000" if text == "-0.000" else text


def jog_command(target_mm, *, feed_mm_min: float, relative: bool) -> str:
    """``$J=`` line for a relative (G91) or machine-coordinate absolute (G53 G90) jog, in mm.

    ``target_mm`` is three numbers; relative jogs leave out zero axes.
    """
    words = ["G91", "G21"] if relative else ["G53", "G90", "G21"]
    for axis, value in zip("XYZ", target_mm, strict=True):
        if relative and abs(value) < 5e-4:
            continue
        words.append(f"{axis}{format_mm(value)}")
    words.append(f"F{feed_mm_min:.1f}")
    return "$J=" + " ".join(words)


def round_mm(values) -> list[float]:
    """Round to the 0.001 mm that :func:`format_mm` sends, so checks see what is sent."""
    return [float(format_mm(float(v))) for v in values]


def step_time_s(distance_mm: float, *, feed_mm_min: float, max_rate_mm_min: float, accel_mm_s2: float) -> float:
    """Time of a point-to-point move along one axis with a trapezoidal speed profile.

    The cruise speed is the lower of the feed and the axis max rate; the axis accelerates
    and decelerates at ``accel_mm_s2`` (GRBL's planner, without junctions).
    """
    distance = abs(distance_mm)
    if distance == 0.0:
        return 0.0
    speed = min(feed_mm_min, max_rate_mm_min) / 60.0  # mm/s
    if speed <= 0 or accel_mm_s2 <= 0:
        return math.inf
    ramp_mm = speed * speed / accel_mm_s2  # distance spent accelerating plus decelerating
    if distance >= ramp_mm:
        return distance / speed + speed / accel_mm_s2
    return 2.0 * math.sqrt(distance / accel_mm_s2)


def stopping_speed_mm_s(distance_mm: float, *, accel_mm_s2: float, check_s: float) -> float:
    """The speed from which a jog, checked every ``check_s`` and then cancelled (0x85, a ramp
    down at ``accel_mm_s2``), stops within ``distance_mm``: v*dt + v^2/(2a) = distance."""
    a, dt = accel_mm_s2, check_s
    return a * (math.sqrt(dt * dt + 2.0 * distance_mm / a) - dt)


def rate_warnings(settings: dict[int, float], feed_mm_min: float) -> list[str]:
    """Axes whose ``$11x`` max rate and ``$12x`` acceleration cannot do the paper's step in time."""
    warnings = []
    for i, axis in enumerate("XYZ"):
        rate, accel = settings.get(110 + i), settings.get(120 + i)
        if rate is None or accel is None:
            continue
        t = step_time_s(PAPER_STEP_MM, feed_mm_min=feed_mm_min, max_rate_mm_min=rate, accel_mm_s2=accel)
        if t > PAPER_STEP_TIME_S:
            warnings.append(
                f"{axis}: a {PAPER_STEP_MM:g} mm step takes {t:.2f} s at feed {feed_mm_min:g} mm/min "
                f"(${110 + i}={rate:g} mm/min, ${120 + i}={accel:g} mm/s^2); the paper's 1.5 Hz loop "
                f"needs about {PAPER_STEP_TIME_S:g} s or less"
            )
    return warnings


def move_time_s(delta_mm, *, feed_mm_min: float, settings: dict[int, float]) -> float:
    """A conservative duration of a straight move by ``delta_mm``: the slowest axis, at full distance."""
    length = math.sqrt(sum(float(d) ** 2 for d in delta_mm))
    if length == 0.0:
        return 0.0
    times = []
    for i, d in enumerate(delta_mm):
        if abs(float(d)) < 1e-9:
            continue
        rate = settings.get(110 + i, feed_mm_min)
        accel = settings.get(120 + i, 10.0)
        times.append(step_time_s(length, feed_mm_min=feed_mm_min, max_rate_mm_min=rate, accel_mm_s2=accel))
    return max(times) if times else 0.0


# Machine states by what a stop may do next. A reset in a moving state gives ALARM:3 (6 while
# homing); in a state at rest it keeps the position (realtime_cmds.md, "0x18").
def is_moving(status: StatusReport) -> bool:
    """Whether the steppers may be running: a jog, a run, homing, a hold still decelerating
    (``Hold:1``), a door parking or restoring (``Door:2``, ``Door:3``)."""
    if status.state in ("Jog", "Run", "Home"):
        return True
    if status.state == "Hold":
        return status.substate != 0
    if status.state == "Door":
        return status.substate in (2, 3)
    return False


def stop_time_s(speed_mm_min: float | None, settings: dict[int, float]) -> float:
    """A conservative time for GRBL to decelerate to rest: the speed (or, unknown, the fastest
    ``$110-$112`` max rate) over the lowest ``$120-$122`` acceleration, s."""
    rates = [settings.get(110 + i) for i in range(3)]
    known_rates = [r for r in rates if r is not None and r > 0]
    if speed_mm_min is None or not math.isfinite(speed_mm_min) or speed_mm_min < 0:
        speed_mm_min = max(known_rates) if known_rates else 0.0
    accels = [settings.get(120 + i, 10.0) for i in range(3)]  # GRBL's default is 10 mm/s^2
    accel = min(a for a in accels if a > 0) if any(a > 0 for a in accels) else 10.0
    return speed_mm_min / 60.0 / accel
