"""``rig.toml``: load and validate a rig description, then open it.

A rig file names a stage and a sensor; either may be ``sim``::

    task = "ball"              # what is under the sensor; needed where a part is simulated
    [stage]
    kind = "grbl"
    port = "/dev/ttyUSB0"      # the only other required key of a GRBL stage
    [sensor]
    kind = "camera"
    device = 0
    [guard]                    # optional contact guard
    max_deviation = 60.0

Every key is checked before any device is opened: unknown keys, wrong types and inverted
limits are a :class:`~tactile_studio.errors.ConfigError` naming the key. The documented
example is ``docs/rig.example.toml``; the guide is ``docs/real-rig.md``.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from tactile_studio.errors import ConfigError
from tactile_studio.rig.base import Limits, Rig, Stage
from tactile_studio.rig.camera import CameraConfig, CameraSensor
from tactile_studio.rig.grbl import GrblConfig, GrblStage
from tactile_studio.rig.guard import GuardConfig, GuardedStage
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL, LEVELS

TASKS = ("ball", "stick", "die")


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


@dataclass(frozen=True)
class RigConfig:
    """A validated rig file."""

    path: str
    task: str | None
    stage: GrblConfig | SimStageConfig
    sensor: CameraConfig | SimSensorConfig
    guard: GuardConfig | None
    level: str = DEFAULT_LEVEL  # the simulator level of the simulated parts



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
TOP_KEYS = ("task", "level", "stage", "sensor", "guard")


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
        guard = _parse_guard(data["guard"]) if "guard" in data else None
        simulated = isinstance(stage, SimStageConfig) or isinstance(sensor, SimSensorConfig)
        if simulated and task is None:
            raise ConfigError(f"task is required when a part is 'sim': one of {', '.join(TASKS)}")
        level = data.get("level", DEFAULT_LEVEL)
        if level not in LEVELS:
            raise ConfigError(f"level must be one of {', '.join(LEVELS)} (the simulator's), got {level!r}")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return RigConfig(path=path, task=task, stage=stage, sensor=sensor, guard=guard, level=level)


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


# ---------------------------------------------------------------------- building
def _open_sim_rig(task: str, level: str, seed) -> Rig:
    """The simulated rig of ``task`` at ``level``, through the public factory (patched in tests)."""
    from tactile_studio.rig import factory

    return factory.open_rig(factory.sim_spec(task, level), seed=seed)


class SimFollowerSensor:
    """Simulated tactile images that follow another (real) stage.

    Before each read the simulated stage moves to the real stage's position plus
    ``offset_mm``, clipped to the simulated stage's limits.
    """

    def __init__(self, stage: Stage, sim_rig: Rig, offset_mm=(0.0, 0.0, 0.0)):
        self.stage = stage
        self.sim_rig = sim_rig
        self.offset_mm = np.asarray(offset_mm, dtype=float)

    @property
    def native_size(self) -> tuple[int, int]:
        return self.sim_rig.sensor.native_size

    def follow(self) -> np.ndarray:
        """Move the simulated stage under the real one; returns the simulated target (3,) mm."""
        sim_stage = self.sim_rig.stage
        target = sim_stage.limits.clip(np.asarray(self.stage.position_mm, dtype=float) + self.offset_mm)
        sim_stage.move_to(*target)
        return target

    def read(self) -> np.ndarray:
        self.follow()
        return self.sim_rig.sensor.read()

    def background(self) -> np.ndarray:
        return self.sim_rig.sensor.background()

    def force_n(self) -> float:
        """The simulated contact force at the followed position (N)."""
        return _sim_force(self.sim_rig)()

    def close(self) -> None:
        self.sim_rig.close()


class _SimStageRig(Rig):
    """A camera on the simulated stage: closing releases the whole simulated rig."""

    def __init__(self, sim_rig: Rig, sensor, **kw):
        super().__init__(sim_rig.stage, sensor, start_mm=getattr(sim_rig, "start_mm", None), **kw)
        self._sim = sim_rig

    def close(self) -> None:
        try:
            self.sensor.close()
        finally:
            self._sim.close()


def _sim_force(rig: Rig):
    def force_n() -> float:
        value = rig.force_n()  # the simulated load cell
        if value is None:
            truth = rig.ground_truth()
            value = truth.force_n if truth is not None else 0.0
        return float(value)

    return force_n


def open_stage(config: RigConfig) -> Stage:
    """Open only the stage of a real rig file (for the ``stage`` command: no camera needed)."""
    if isinstance(config.stage, SimStageConfig):
        raise ConfigError(f"{config.path}: the stage is 'sim'; open the whole rig instead")
    return GrblStage(config.stage)


def build_rig(config: RigConfig, *, seed=0) -> Rig:
    """Open the devices of a validated rig file. Nothing moves."""
    spec, task = config.path, config.task
    sim: Rig | None = None  # where the force comes from the simulator
    if isinstance(config.stage, SimStageConfig):
        sim = _open_sim_rig(task, config.level, seed)
        if isinstance(config.sensor, SimSensorConfig):
            rig = sim
        else:
            try:
                camera = CameraSensor(config.sensor)
            except BaseException:
                sim.close()
                raise
            rig = _SimStageRig(sim, camera, spec=spec, task=task)
        force = _sim_force(sim)
    else:
        stage = GrblStage(config.stage)
        try:
            if isinstance(config.sensor, SimSensorConfig):
                sim = _open_sim_rig(task, config.level, seed)
                sensor = SimFollowerSensor(stage, sim, config.sensor.offset_mm)
                force = sensor.force_n
            else:
                sensor = CameraSensor(config.sensor)
                force = None
        except BaseException:
            stage.close()
            raise
        rig = Rig(stage, sensor, spec=spec, task=task, start_mm=config.stage.start_mm)
    if config.guard is not None:
        guard = config.guard
        stiffness = sim.gel_stiffness_n_per_mm if sim is not None else None
        if guard.gel_stiffness_n_per_mm is None and stiffness is not None:
            guard = replace(guard, gel_stiffness_n_per_mm=stiffness)  # the force is the simulated gel's
        rig.stage = GuardedStage(rig.stage, rig.sensor, guard, force_n=force)
    return rig


def open_rig_from_toml(path, *, seed=0) -> Rig:
    """Validate ``path``, then open its devices (the ``open_rig("rig.toml")`` path)."""
    return build_rig(load_rig_config(path), seed=seed)
