"""Opening a rig described by ``rig.toml`` (parsed and validated by :mod:`tactile_studio.rig.config`).

Real parts become drivers (:class:`~tactile_studio.rig.grbl.GrblStage`,
:class:`~tactile_studio.rig.camera.CameraSensor`), simulated ones the simulated rig; a real
stage with a simulated sensor gives a :class:`SimFollowerSensor` (the simulated gel follows
the real carriage).
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from tactile_studio.errors import ConfigError
from tactile_studio.rig.base import Rig, Stage
from tactile_studio.rig.camera import CameraSensor
from tactile_studio.rig.config import RigConfig, SimSensorConfig, SimStageConfig, load_rig_config
from tactile_studio.rig.grbl import GrblStage
from tactile_studio.rig.guard import GuardedStage

log = logging.getLogger(__name__)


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
        """The simulated contact force at the followed position (N): the simulated stage follows
        first, so the guard's check after a move or a back-off never reads a stale force."""
        self.follow()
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
            rig = _SimStageRig(sim, camera, spec=spec, task=task, reset_config=config.reset)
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
        rig = Rig(stage, sensor, spec=spec, task=task, start_mm=config.stage.start_mm, reset_config=config.reset)
    if config.guard is None:  # only where the file says [guard] enabled = false
        message = (f"the contact guard is off ([guard] enabled = false in {spec}): nothing stops the sensor "
                   "pressing too hard into the object; delete that line to turn it back on")
        rig.warnings.append(message)
        log.warning(message)
    else:
        guard = config.guard
        stiffness = sim.gel_stiffness_n_per_mm if sim is not None else None
        if guard.gel_stiffness_n_per_mm is None and stiffness is not None:
            guard = replace(guard, gel_stiffness_n_per_mm=stiffness)  # the force is the simulated gel's
        rig.stage = GuardedStage(rig.stage, rig.sensor, guard, force_n=force)
    return rig


def open_rig_from_toml(path, *, seed=0) -> Rig:
    """Validate ``path``, then open its devices (the ``open_rig("rig.toml")`` path)."""
    return build_rig(load_rig_config(path), seed=seed)
