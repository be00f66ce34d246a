"""``rig.toml``: load and validate a rig description (:mod:`tactile_studio.rig.rig_build` opens it).

A rig file names a stage and a sensor; either may be ``sim``::

    task = "ball"              # what is under the sensor; needed where a part is simulated
    [stage]
    kind = "grbl"
    port = "/dev/ttyUSB0"      # the only other required key of a GRBL stage
    [sensor]
    kind = "camera"
    device = 0
    [guard]                    # the contact guard: on without this table; enabled = false turns it off
    max_deviation = 60.0
    [reset]                    # optional: how the object gets back between episodes (hardware)
    kind = "wait"
    seconds = 2.0

Every key is checked before any device is opened: unknown keys, wrong types and inverted
limits are a :class:`~tactile_studio.errors.ConfigError` naming the key. The documented
example is ``docs/rig.example.toml``; the guide is ``docs/real-rig.md``.
"""

from __future__ import annotations

import difflib
import math
import os
from dataclasses import dataclass
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from tactile_studio.errors import ConfigError
from tactile_studio.rig.base import Limits
from tactile_studio.rig.camera import CameraConfig
from tactile_studio.rig.grbl import MAX_BAUD, GrblConfig
from tactile_studio.rig.guard_config import GuardConfig, default_guard
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL, level_problem
from tactile_studio.tasks import TASK_NAMES as TASKS


@dataclass(frozen=True)
class SimStageConfig:
    """The stage is the simulated rig's stage."""


@dataclass(frozen=True)
class SimSensorConfig:
    """Simulated tactile images of the task, following the rig's stage.

    With a real stage, the simulated sensor is moved to the real position plus
    ``offset_mm`` (clipped to the simulated stage's limits) before each read.
    """

    offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)


RESET_KINDS = ("wait", "serial", "prompt")


MAX_WAIT_S = 3600.0  # a reset that takes longer than an hour is a mistake (and 1e12 s overflows sleep())


def _non_negative(owner: str, name: str, value, what: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= MAX_WAIT_S:
        raise ConfigError(f"{owner}.{name} must be a number from 0 to {MAX_WAIT_S:g} ({what}), got {value!r}")


@dataclass(frozen=True)
class ResetConfig:
    """How the object gets back to its start between collected episodes on hardware.

    Plain data: :func:`tactile_studio.data.resets.reset_for` turns it into a reset hook.
    Every kind lifts the sensor first. A simulated rig ignores it (the simulator resets itself).
    """

    kind: str = "wait"  # "wait", "serial" (a resetter on its own port) or "prompt" (ask at the terminal)
    seconds: float = 2.0  # wait: how long the ball takes to roll back / the stick to centre, s
    port: str | None = None  # serial: the resetter's port or a serial_for_url URL (never the stage's)
    line: str = "RESET"  # serial: the line sent (a newline is added)
    baud: int = 115200  # serial
    wait_s: float = 3.0  # serial: how long to wait for the resetter's answer line, s

    def __post_init__(self) -> None:
        if self.kind not in RESET_KINDS:
            raise ConfigError(f"ResetConfig.kind must be one of {', '.join(repr(k) for k in RESET_KINDS)}, "
                              f"got {self.kind!r}")
        _non_negative("ResetConfig", "seconds", self.seconds, "seconds to wait")
        _non_negative("ResetConfig", "wait_s", self.wait_s, "seconds to wait for the resetter's answer")
        if isinstance(self.baud, bool) or not isinstance(self.baud, int) or not 0 < self.baud <= MAX_BAUD:
            raise ConfigError(f"ResetConfig.baud must be a positive integer of at most {MAX_BAUD} such as 115200, "
                              f"got {self.baud!r}")
        if not isinstance(self.line, str) or not self.line.strip() or "\n" in self.line.strip() \
                or "\r" in self.line.strip():
            raise ConfigError(f"ResetConfig.line must be one non-empty line of text such as \"RESET\", got {self.line!r}")
        if self.port is not None and (not isinstance(self.port, str) or not self.port.strip()):
            raise ConfigError(f"ResetConfig.port must name a serial port or URL such as /dev/ttyUSB1, got {self.port!r}")
        if self.kind == "serial" and self.port is None:
            raise ConfigError("ResetConfig.port is required for a 'serial' reset: the resetter's own serial port "
                              "(not the stage's), e.g. /dev/ttyUSB1")
        object.__setattr__(self, "seconds", float(self.seconds))
        object.__setattr__(self, "wait_s", float(self.wait_s))


@dataclass(frozen=True)
class RigConfig:
    """A validated rig file."""

    path: str
    task: str | None
    stage: GrblConfig | SimStageConfig
    sensor: CameraConfig | SimSensorConfig
    guard: GuardConfig | None  # None only where [guard] says enabled = false: the default is on
    level: str = DEFAULT_LEVEL  # the simulator level of the simulated parts
    reset: ResetConfig | None = None  # [reset]; None: the default (a 2 s wait on hardware)



# ---------------------------------------------------------------------- value checkers
def _type_name(value) -> str:
    return {bool: "boolean", int: "integer", float: "number", str: "string", list: "array", dict: "table"}.get(
        type(value), type(value).__name__
    )


def _num(key, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{key} must be a finite number, got {v!r} ({_type_name(v)})")
    return float(v)


def _int(key, v):
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{key} must be an integer, got {v!r} ({_type_name(v)})")
    return v


def _str(key, v):
    if not isinstance(v, str) or not v.strip():
        raise ConfigError(f"{key} must be a non-empty string, got {v!r} ({_type_name(v)})")
    return v


def _bool(key, v):
    if not isinstance(v, bool):
        raise ConfigError(f"{key} must be true or false, got {v!r} ({_type_name(v)})")
    return v


def _numbers(key, v, n, what):
    if not isinstance(v, list) or len(v) != n:
        raise ConfigError(f"{key} must be {what}, got {v!r}")
    return tuple(_num(f"{key}[{i}]", x) for i, x in enumerate(v))


def _vec3(key, v):
    return _numbers(key, v, 3, "three numbers [x, y, z] in mm")


def _pair(key, v):
    lo, hi = _numbers(key, v, 2, "two numbers [min, max] in mm")
    if lo >= hi:
        raise ConfigError(f"{key} is inverted or empty: min {lo:g} must be below max {hi:g}")
    return lo, hi


def _device(key, v):
    if isinstance(v, bool) or not isinstance(v, (int, str)):
        raise ConfigError(f"{key} must be a camera index (0), a device path or a video file/URL, got {v!r}")
    if isinstance(v, int) and v < 0:
        raise ConfigError(f"{key} = {v} is not a camera: an index is 0 or more (0 is the first camera), "
                          "or give a device path such as \"/dev/video0\", a video file or a URL")
    return v


def _corners(key, v):
    if not isinstance(v, list) or len(v) != 4:
        raise ConfigError(f"{key} must be four [x, y] pixel points (TL, TR, BR, BL), got {v!r}")
    return tuple(_numbers(f"{key}[{i}]", c, 2, "a point [x, y] in pixels") for i, c in enumerate(v))


def _size(key, v):
    if not isinstance(v, list) or len(v) != 2:
        raise ConfigError(f"{key} must be [height, width] in pixels, got {v!r}")
    return tuple(_int(f"{key}[{i}]", x) for i, x in enumerate(v))


GRBL_KEYS = {
    "kind": _str, "port": _str, "baud": _int, "feed_mm_min": _num, "start_mm": _vec3, "limits": None,
    "connect_timeout_s": _num, "boot_wait_s": _num, "command_timeout_s": _num, "motion_margin_s": _num,
    "homing_timeout_s": _num, "poll_interval_s": _num, "stop_timeout_s": _num, "position_tolerance_mm": _num,
}
LIMIT_KEYS = {"x_mm": _pair, "y_mm": _pair, "z_mm": _pair}
CAMERA_KEYS = {
    "kind": _str, "device": _device, "width": _int, "height": _int, "fps": _num, "crop_fraction": _num,
    "warp_corners": _corners, "warp_size": _size, "background_frames": _int, "read_timeout_s": _num,
    "open_timeout_s": _num, "loop": _bool,
}
SIM_STAGE_KEYS = {"kind": _str}
SIM_SENSOR_KEYS = {"kind": _str, "offset_mm": _vec3}
GUARD_KEYS = {"enabled": _bool, "max_deviation": _num, "max_force_n": _num, "step_mm": _num, "percentile": _num,
              "gel_stiffness_n_per_mm": _num, "force_step_fraction": _num, "release_fraction": _num}
# [reset]: the keys each kind takes (kind is always allowed)
RESET_KEYS = {"kind": _str, "seconds": _num, "port": _str, "line": _str, "baud": _int, "wait_s": _num}
RESET_KIND_KEYS = {"wait": ("seconds",), "serial": ("port", "line", "baud", "wait_s"), "prompt": ()}
TOP_KEYS = ("task", "level", "stage", "sensor", "guard", "reset")


def _check_keys(section: str, table, spec: dict, what: str) -> dict:
    if not isinstance(table, dict):
        raise ConfigError(f"[{section}] must be a table, got {table!r}")
    out = {}
    for key, value in table.items():
        if key not in spec:
            near = difflib.get_close_matches(key, list(spec), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ConfigError(f"unknown key {section}.{key}{hint}; valid keys for {what}: {', '.join(spec)}")
        check = spec[key]
        out[key] = value if check is None else check(f"{section}.{key}", value)
    return out


def _kind(section: str, table, kinds: tuple[str, ...]) -> str:
    if not isinstance(table, dict):
        raise ConfigError(f"[{section}] must be a table, got {table!r}")
    if "kind" not in table:
        raise ConfigError(f"{section}.kind is required: one of {', '.join(repr(k) for k in kinds)}")
    kind = table["kind"]
    if kind not in kinds:
        raise ConfigError(f"{section}.kind must be one of {', '.join(repr(k) for k in kinds)}, got {kind!r}")
    return kind


def _parse_stage(table) -> GrblConfig | SimStageConfig:
    if _kind("stage", table, ("grbl", "sim")) == "sim":
        _check_keys("stage", table, SIM_STAGE_KEYS, "a 'sim' stage")
        return SimStageConfig()
    values = _check_keys("stage", table, GRBL_KEYS, "a 'grbl' stage")
    values.pop("kind")
    if "port" not in values:
        raise ConfigError("stage.port is required for a GRBL stage, e.g. port = \"/dev/ttyUSB0\"")
    if "limits" in values:
        limits = _check_keys("stage.limits", values["limits"], LIMIT_KEYS, "[stage.limits]")
        missing = [k for k in LIMIT_KEYS if k not in limits]
        if missing:
            raise ConfigError(f"stage.limits needs all of x_mm, y_mm, z_mm; missing {', '.join(missing)}")
        values["limits"] = Limits(**limits)
    try:
        return GrblConfig(**values)
    except ConfigError as exc:
        raise ConfigError(f"[stage]: {exc}") from None


def _parse_sensor(table) -> CameraConfig | SimSensorConfig:
    if _kind("sensor", table, ("camera", "sim")) == "sim":
        values = _check_keys("sensor", table, SIM_SENSOR_KEYS, "a 'sim' sensor")
        return SimSensorConfig(offset_mm=values.get("offset_mm", (0.0, 0.0, 0.0)))
    values = _check_keys("sensor", table, CAMERA_KEYS, "a 'camera' sensor")
    values.pop("kind")
    try:
        return CameraConfig(**values)
    except ConfigError as exc:
        raise ConfigError(f"[sensor]: {exc}") from None


def _parse_guard(table) -> GuardConfig | None:
    values = _check_keys("guard", table, GUARD_KEYS, "[guard]")
    if not values.pop("enabled", True):
        return None
    try:
        return GuardConfig(**values)
    except ConfigError as exc:
        raise ConfigError(f"[guard]: {exc}") from None


def _port_key(port: str) -> str:
    """A port compared for sameness: device paths through their symlinks (/dev/serial/by-id/...)."""
    port = port.strip()
    return port if "://" in port or not port.startswith(("/", "~", ".")) else os.path.realpath(os.path.expanduser(port))


def _parse_reset(table, stage: GrblConfig | SimStageConfig) -> ResetConfig:
    values = _check_keys("reset", table, RESET_KEYS, "[reset]")
    kind = values.get("kind", "wait")
    if kind not in RESET_KINDS:
        raise ConfigError(f"reset.kind must be one of {', '.join(repr(k) for k in RESET_KINDS)}, got {kind!r}: "
                          "\"wait\" (lift, wait `seconds`), \"serial\" (lift, send `line` to a resetter on `port`) "
                          "or \"prompt\" (lift, ask at the terminal)")
    takes = RESET_KIND_KEYS[kind]
    for key in values:
        if key != "kind" and key not in takes:
            owner = next(k for k, keys in RESET_KIND_KEYS.items() if key in keys)
            allowed = ", ".join(("kind", *takes))
            raise ConfigError(f"reset.{key} is for kind = {owner!r}, not {kind!r}; a {kind!r} reset takes {allowed}")
    if kind == "serial":
        if "port" not in values:
            raise ConfigError("reset.port is required for a 'serial' reset: give the resetter's own serial port "
                              "(not the stage's), e.g. port = \"/dev/ttyUSB1\" (or loop://, socket://host:port)")
        if isinstance(stage, GrblConfig) and _port_key(values["port"]) == _port_key(stage.port):
            raise ConfigError(f"reset.port {values['port']!r} is the stage's port (stage.port {stage.port!r}); "
                              "the resetter needs a serial port of its own, e.g. port = \"/dev/ttyUSB1\"")
    try:
        return ResetConfig(**values)
    except ConfigError as exc:
        raise ConfigError(f"[reset]: {exc}") from None


def parse_rig_config(data: dict, *, path: str = "rig.toml") -> RigConfig:
    """Validate a parsed rig table; ConfigError names the file and the key."""
    try:
        for key in data:
            if key not in TOP_KEYS:
                near = difflib.get_close_matches(key, TOP_KEYS, n=1)
                hint = f" (did you mean {near[0]!r}?)" if near else ""
                raise ConfigError(f"unknown key {key!r}{hint}; valid top-level keys: {', '.join(TOP_KEYS)}")
        for section in ("stage", "sensor"):
            if section not in data:
                raise ConfigError(f"a [{section}] table is required")
        task = data.get("task")
        if task is not None and task not in TASKS:
            raise ConfigError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
        stage = _parse_stage(data["stage"])
        sensor = _parse_sensor(data["sensor"])
        reset = _parse_reset(data["reset"], stage) if "reset" in data else None
        simulated = isinstance(stage, SimStageConfig) or isinstance(sensor, SimSensorConfig)  # a force is known
        guard = _parse_guard(data["guard"]) if "guard" in data else default_guard(measures_force=simulated)
        if simulated and task is None:
            raise ConfigError(f"task is required when a part is 'sim': one of {', '.join(TASKS)}")
        level = data.get("level", DEFAULT_LEVEL)
        if problem := level_problem(level):
            raise ConfigError(f"level: {problem}")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return RigConfig(path=path, task=task, stage=stage, sensor=sensor, guard=guard, level=level, reset=reset)


def load_rig_config(path) -> RigConfig:
    """Read and validate a ``rig.toml`` without opening anything."""
    path = Path(path).expanduser()
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read the rig file {str(path)!r}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError(
            f"{path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} on line {line}); TOML files are UTF-8: "
            "save the rig file as UTF-8 (an editor's 'Save with encoding', or iconv -f latin1 -t utf-8)"
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return parse_rig_config(data, path=str(path))
