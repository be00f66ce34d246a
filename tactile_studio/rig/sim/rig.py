"""The simulated rig: a MuJoCo stage and a GelSight optical model over the same world."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numpy as np

from tactile_studio.rig.base import GroundTruth, Rig
from tactile_studio.rig.factory import sim_spec
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL, BenchEffects, check_level, effects_for
from tactile_studio.rig.sim.gel_bench import GelSurface
from tactile_studio.rig.sim.optics import GelOptics, OpticsConfig
from tactile_studio.rig.sim.stage import SimStage
from tactile_studio.rig.sim.tasks import PixelGrid, make_task
from tactile_studio.rig.sim.tasks.base import CONTACT_EPS_MM
from tactile_studio.rig.sim.world import PhysicsConfig, SimWorld

if TYPE_CHECKING:
    from tactile_studio.rig.sim.camera_bench import BenchCamera



def pixel_grid(config: OpticsConfig) -> PixelGrid:
    """Sensor-frame pixel centres (mm): columns grow with +x, rows with -y, origin at the centre."""
    h, w, s = config.height_px, config.width_px, config.mm_per_px
    return PixelGrid(x_mm=(np.arange(w) + 0.5 - w / 2) * s, y_mm=(h / 2 - np.arange(h) - 0.5) * s)


class SimSensor:
    """The simulated GelSight: renders the world's gel indentation through the optics."""

    def __init__(self, world: SimWorld, optics: GelOptics, *, camera: BenchCamera | None = None,
                 gel: GelSurface | None = None):
        """Args:
            world: the simulated world the sensor looks at.
            optics: the ideal optical model (indentation -> image).
            camera: the bench level's camera and lights (noise, flicker, warm-up drift,
                vignetting, lens, marks; its latency is the world's history); None: the ideal camera.
            gel: the bench level's gel surface (a fading imprint, shear); None: an ideal gel.
        """
        self._world = world
        self._optics = optics
        self._grid = pixel_grid(optics.config)
        self._render_lock = threading.Lock()  # the noise generator is not thread-safe
        self._camera = camera
        self._gel = gel
        self._background = None

    @property
    def native_size(self) -> tuple[int, int]:
        return self._grid.shape

    @property
    def grid(self) -> PixelGrid:
        return self._grid

    @property
    def optics(self) -> GelOptics:
        return self._optics

    def indentation_mm(self) -> np.ndarray:
        """(H, W) float32 true indentation of the gel, mm (ground truth)."""
        qpos, carriage = self._world.snapshot()
        return self._world.task.indentation_mm(qpos, carriage, self._grid)

    def read(self) -> np.ndarray:
        if self._camera is None and self._gel is None:
            indent = self.indentation_mm()
            with self._render_lock:
                return self._optics.render(indent)
        world = self._world
        latency = self._camera.config.latency_s if self._camera is not None else 0.0
        with world.lock:
            t_s = world.sim_time_s
            qpos, carriage = world.snapshot_at(latency)
            shear_force = world.pad_tangential_force_n() if self._gel is not None else None
        indent = world.task.indentation_mm(qpos, carriage, self._grid)
        with self._render_lock:
            if self._gel is not None:
                indent = self._gel.surface(indent, t_s, shear_force)
            if self._camera is None:
                return self._optics.render(indent)
            return self._camera.frame(self._optics.base_levels(), self._optics.shading(indent), t_s)

    def background(self) -> np.ndarray:
        """The no-contact reference frame. On the bench level, the one captured when the
        sensor was switched on: the LEDs' warm-up makes it stale, as on a real bench."""
        if self._camera is None:
            return self._optics.background()
        if self._background is None:
            self._background = self._camera.background(self._optics.base_levels())
        return self._background.copy()

    def save_state(self) -> tuple:
        """The sensor's memory: the gel surface's imprint and clock, the camera's time on (its
        noise draws are its own)."""
        gel = None if self._gel is None else self._gel.save_state()
        camera = None if self._camera is None else self._camera.on_time_s
        return gel, camera, self._background

    def load_state(self, state: tuple) -> None:
        gel, camera, background = state
        if self._gel is not None and gel is not None:
            self._gel.load_state(gel)
        if self._camera is not None and camera is not None:
            self._camera.on_time_s = camera
        self._background = None if background is None else background.copy()

    def reseed(self, rng: np.random.Generator) -> None:
        """A rig reset: the noise sequence restarts, the gel is at rest, the camera has been on
        for a drawn while."""
        self._optics.reseed(rng.integers(2**63))
        if self._gel is not None:
            self._gel.reset()
        if self._camera is not None:
            self._camera.reseed(rng)

    def close(self) -> None:
        pass

    def __enter__(self) -> SimSensor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SimRig(Rig):
    """A rig whose stage and sensor share one simulated world, with ground truth."""

    def __init__(self, world: SimWorld, stage: SimStage, sensor: SimSensor, *, seed, level: str = "ideal",
                 effects: BenchEffects | None = None):
        super().__init__(stage, sensor, spec=sim_spec(world.task.name, level), task=world.task.name,
                         start_mm=world.task.start_mm)
        self.world = world
        self.sim_stage = stage  # the simulated stage itself: rig.stage may be wrapped (a rig.toml's guard)
        self.level = level
        self.effects = effects
        self._rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    @property
    def is_simulated(self) -> bool:
        return True

    @property
    def moves_take_time(self) -> bool:
        """Only in real time (the studio's simulator): else a move is computed in milliseconds."""
        return bool(self.world.config.realtime)

    def force_n(self) -> float:
        """The simulated load cell (the gel pad's spring force), N."""
        with self.world.lock:
            return self.world.force_n()

    @property
    def gel_stiffness_n_per_mm(self) -> float:
        """The simulated gel's spring rate, N/mm (a yielding gel's: its stiffest against the object)."""
        return self.world.gel_stiffness_n_per_mm

    def clock_s(self) -> float:
        return self.world.sim_time_s

    def reset(self, seed: int | np.random.Generator | None = None) -> None:
        """Lift the sensor, put it at the task's start pose and reset the object.

        Args:
            seed: a seed or generator for this reset; by default the rig's own generator,
                so a sequence of resets is reproducible from the rig's seed.
        """
        rng = self._rng if seed is None else np.random.default_rng(seed)
        stage = self.sim_stage
        stage.unlock()
        here = stage.position_mm
        lift_z = max(here[2], self.world.task.start_mm[2])
        if lift_z > here[2] + 1e-6:
            stage.move_to(here[0], here[1], lift_z)
        self.world.reset_data()
        if self.effects is not None:
            stage.reseed(rng)
        stage.reset_to(self.world.task.start_mm)
        self.world.task.reset(self.world, rng)
        sensor: SimSensor = self.sensor  # type: ignore[assignment]
        sensor.reseed(rng)

    def press(self, depth_mm: float, *, step_mm: float = 0.1, contact_n: float = 0.05) -> None:
        """Lower the sensor until the load cell feels contact, then press ``depth_mm`` deeper.

        Stops at the bottom of the travel if nothing is touched.
        """
        stage = self.sim_stage
        while self.force_n() < contact_n:
            here = stage.position_mm
            if here[2] - step_mm < stage.limits.z_mm[0]:
                return
            stage.move_by(0.0, 0.0, -step_mm)
        z_target = max(stage.limits.z_mm[0], stage.position_mm[2] - depth_mm)
        here = stage.position_mm
        stage.move_to(here[0], here[1], z_target)

    def sim_state(self) -> tuple:
        """A snapshot of the whole simulated rig (world, stage, sensor memory) that
        :meth:`set_sim_state` puts back, here or on a twin opened with the same task and level
        (the oracle planner rolls candidate plans out on a twin). The noise draws are not part
        of it: a twin's frames differ from this rig's by the sensor's noise."""
        stage = self.sim_stage
        sensor: SimSensor = self.sensor  # type: ignore[assignment]
        return self.world.save_state(), stage.save_state(), sensor.save_state()

    def set_sim_state(self, state: tuple) -> None:
        world, stage_state, sensor_state = state
        self.world.load_state(world)
        self.sim_stage.load_state(stage_state)
        self.sensor.load_state(sensor_state)  # type: ignore[attr-defined]

    def ground_truth(self) -> GroundTruth:
        qpos, carriage = self.world.snapshot()
        task = self.world.task
        sensor: SimSensor = self.sensor  # type: ignore[assignment]
        grid = sensor.grid
        indent = task.indentation_mm(qpos, carriage, grid)
        mask = indent > CONTACT_EPS_MM
        centroid = None
        if mask.any():
            weight = np.where(mask, indent, 0.0)
            total = weight.sum()
            centroid = np.array([(weight.sum(axis=0) * grid.x_mm).sum() / total,
                                 (weight.sum(axis=1) * grid.y_mm).sum() / total])
        pos, quat = task.object_pose(qpos)
        extra = task.truth_extra(qpos)
        with self.world.lock:
            force = self.world.force_n()
        return GroundTruth(
            object_pos_mm=pos,
            object_quat=quat,
            force_n=force,
            contact_area_mm2=float(mask.sum()) * grid.mm_per_px**2,
            contact_centroid_mm=centroid,
            max_indent_mm=float(indent.max()),
            die_top_face=extra.pop("die_top_face", None),
            stick_deflection_deg=extra.pop("stick_deflection_deg", None),
            extra=extra,
        )


def open_sim_rig(
    task: str,
    *,
    level: str = DEFAULT_LEVEL,
    seed: int | np.random.Generator | None = 0,
    optics: OpticsConfig | None = None,
    physics: PhysicsConfig | None = None,
    effects: BenchEffects | None = None,
) -> SimRig:
    """Build the simulated rig of a task at a level (``bench``, ``plate`` or ``ideal``), reset to its start state.

    ``effects``: on the bench level, which effects act and their parameters (default: all,
    as :mod:`tactile_studio.rig.sim.bench` gives them); ignored on the ideal level.
    """
    effects = (effects or effects_for(level)) if check_level(level) != "ideal" else None

    def part(name: str):
        return None if effects is None else effects.part(name)

    sim_task = make_task(task, effects)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    gel = GelOptics(optics, seed=rng.integers(2**32))
    cfg = gel.config
    field_half_mm = (cfg.width_px * cfg.mm_per_px / 2, cfg.height_px * cfg.mm_per_px / 2)
    camera_part = part("camera")
    latency_s = camera_part.latency_s if camera_part is not None else 0.0
    world = SimWorld(sim_task, physics, pad_half_mm=field_half_mm, gel=part("gel"), history_s=2 * latency_s,
                     hold_dwell_s=latency_s)
    camera = None
    if camera_part is not None:
        from tactile_studio.rig.sim.camera_bench import BenchCamera

        camera = BenchCamera(camera_part, cfg.height_px, cfg.width_px)
    surface = GelSurface(part("gel"), (cfg.height_px, cfg.width_px), cfg.mm_per_px) if part("gel") else None
    stage = SimStage(world, sim_task.limits, part("stage"))
    rig = SimRig(world, stage, SimSensor(world, gel, camera=camera, gel=surface), seed=rng, level=level,
                 effects=effects)
    rig.reset()
    return rig
