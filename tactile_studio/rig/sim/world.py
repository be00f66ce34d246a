"""The MuJoCo world of the simulated rig: a position-driven CNC carriage with a gel pad.

The carriage rides on x/y/z slide joints driven by stiff position actuators, so a moving
sensor drags what it touches through friction (a mocap body would have no velocity, and
nothing would roll). The gel is a pad on a z slide joint with a spring: its compression
is the gel's indentation and its spring force the load cell reading. The pad bottoms out
at ``gel_travel_mm`` like a gel on its acrylic backing.

World frame: metres inside MuJoCo, millimetres at every interface. The table surface is
z = 0; the carriage origin is the centre of the *undeformed* gel surface, so the stage
position (x, y, z) is where that surface is.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from tactile_studio.errors import ConfigError
from tactile_studio.rig.sim.bench import GelBench
from tactile_studio.rig.sim.gel_bed import YIELDING_IMPRATIO, PatchBed, bed_xml
from tactile_studio.rig.sim.tasks.base import STIFF_CONTACT, PixelGrid, SimTask

MM = 1e-3  # metres per millimetre
GEL_STIFFNESS_N_PER_MM = 3.3  # the simulated gel: 0.3 mm -> 1 N, 1.5 mm -> 5 N (the contact guard sizes its steps on it)
GEL_TRAVEL_MM = 3.0  # the gel bottoms out on its acrylic backing here
# The backing is a hard stop: the gel's joint limit, stiffer than the tasks' STIFF_LIMIT
# (0.004 mm past the stop at 130 N, 0.015 mm at 460 N, where that one gave 0.04 and 0.13).
GEL_STOP = 'solreflimit="0.004 1" solimplimit="0.9999 0.99999 0.0001"'


@dataclass
class PhysicsConfig:
    """Physics and motion settings of the simulated stage and gel."""

    timestep_s: float = 0.002  # stable with the stiff carriage servo and the 1.4 g ball
    feed_mm_min: float = 1200.0  # a 6 mm step takes ~0.45 s: the paper's bench ran at 1.5 Hz
    max_feed_mm_min: float = 2400.0  # the fastest jog the studio may ask for (40 mm/s)
    jog_accel_mm_s2: float = 500.0  # jogs ramp up and down at this (a small CNC's $12x), then cruise at the feed
    settle_s: float = 0.04  # after each move, let the scene come to rest
    gel_stiffness_n_per_mm: float = GEL_STIFFNESS_N_PER_MM
    gel_damping_ratio: float = 0.7
    pad_mass_kg: float = 0.05  # the gel and its backing; lighter pads ring against contacts
    gel_travel_mm: float = GEL_TRAVEL_MM  # a hard stop (stiff joint limit), not a soft spring end
    gel_friction: float = 1.0  # silicone gel grips
    carriage_mass_kg: float = 2.0
    carriage_kp_n_per_m: float = 2e5  # a CNC does not yield: 5 N shifts it by 0.025 mm
    realtime: bool = False  # sleep so that simulated motion takes wall-clock time (the studio)

    def __post_init__(self) -> None:
        for name in ("timestep_s", "feed_mm_min", "max_feed_mm_min", "jog_accel_mm_s2", "gel_stiffness_n_per_mm",
                     "gel_travel_mm", "gel_friction", "pad_mass_kg", "carriage_mass_kg", "carriage_kp_n_per_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"PhysicsConfig.{name} must be a positive number, got {value!r}")
        if self.settle_s < 0:
            raise ConfigError(f"PhysicsConfig.settle_s must be >= 0, got {self.settle_s!r}")


def _world_xml(task: SimTask, cfg: PhysicsConfig, pad_half_mm: tuple[float, float], gel: GelBench | None) -> str:
    """The world's MJCF. A yielding ``gel`` (``GelBench.yields``): the bed's tiles on the pad, a
    contact pair per tile and object geom, the pad's spring its stiff mount (gel_bed.py); else the
    pad itself is the gel's surface, its spring the gel."""
    pad_mass = cfg.pad_mass_kg
    k = cfg.gel_stiffness_n_per_mm * 1000.0
    pad_z, tiles, park, pairs, impratio = 0.002, "", "", "", 10
    if gel is not None and gel.yields:
        pad_mass, k = gel.mount_mass_kg, gel.mount_stiffness_n_per_mm * 1000.0
        impratio = YIELDING_IMPRATIO
        pad_z = gel.thickness_mm * MM + 0.002  # the backing, behind the layer
        tiles, park, pairs = bed_xml(gel, task.gel_geoms, task.gel_friction or (cfg.gel_friction, 0.005, 0.0001),
                                     task.gel_condim, cfg.timestep_s)
    damping = 2.0 * cfg.gel_damping_ratio * math.sqrt(k * pad_mass)
    kv = 2.0 * math.sqrt(cfg.carriage_kp_n_per_m * cfg.carriage_mass_kg)
    hx, hy = (v * MM for v in pad_half_mm)
    return f"""
<mujoco model="tactile-rig-{task.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep_s}" integrator="implicitfast" cone="elliptic" impratio="{impratio}"
          {task.option_xml}/>
  <asset>{task.assets_xml()}</asset>
  <worldbody>
    <geom name="table" type="plane" size="0.1 0.1 0.01" pos="0 0 0" friction="{task.table_friction} 0.005 0.0001"
          {task.table_contact_xml} contype="1" conaffinity="1"/>
    {task.bodies_xml()}{park}
    <body name="carriage" pos="0 0 0" gravcomp="1">
      <joint name="stage_x" type="slide" axis="1 0 0"/>
      <joint name="stage_y" type="slide" axis="0 1 0"/>
      <joint name="stage_z" type="slide" axis="0 0 1"/>
      <inertial pos="0 0 0.02" mass="{cfg.carriage_mass_kg}" diaginertia="0.001 0.001 0.001"/>
      <body name="pad" pos="0 0 0" gravcomp="1">
        <joint name="gel" type="slide" axis="0 0 1" stiffness="{k}" damping="{damping}"
               range="-0.0002 {cfg.gel_travel_mm * MM}" {GEL_STOP}/>
        <geom name="pad" type="box" size="{hx} {hy} 0.002" pos="0 0 {pad_z}" mass="{pad_mass}"
              friction="{cfg.gel_friction} 0.005 0.0001" contype="2" conaffinity="2"
              {STIFF_CONTACT}/>{tiles}
      </body>
    </body>
  </worldbody>{pairs}
  <actuator>
    <position name="servo_x" joint="stage_x" kp="{cfg.carriage_kp_n_per_m}" kv="{kv}"/>
    <position name="servo_y" joint="stage_y" kp="{cfg.carriage_kp_n_per_m}" kv="{kv}"/>
    <position name="servo_z" joint="stage_z" kp="{cfg.carriage_kp_n_per_m}" kv="{kv}"/>
  </actuator>
</mujoco>
"""


def _smoothstep(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk-like profile: zero velocity at both ends of a move."""
    return s * s * (3.0 - 2.0 * s)


def _trapezoid(distance_mm: float, speed_mm_s: float, accel_mm_s2: float, dt_s: float) -> np.ndarray:
    """A jog's profile: the fraction of ``distance_mm`` done after each of its ``n`` steps, (n,).

    Ramp up at ``accel_mm_s2``, cruise at ``speed_mm_s``, ramp down (a triangle when the
    move is too short to reach the speed), as a CNC's planner does.
    """
    v, a = speed_mm_s, accel_mm_s2
    if v * v / a > distance_mm:  # never reaches the speed
        v = math.sqrt(a * distance_mm)
    t_ramp = v / a
    t_cruise = (distance_mm - v * t_ramp) / v
    total = 2 * t_ramp + t_cruise
    t = np.minimum(np.arange(1, int(math.ceil(total / dt_s)) + 1) * dt_s, total)
    td = np.clip(t - t_ramp - t_cruise, 0.0, t_ramp)  # time into the ramp down
    s = (0.5 * a * np.minimum(t, t_ramp) ** 2 + v * np.clip(t - t_ramp, 0.0, t_cruise)
         + v * td - 0.5 * a * td**2)
    return np.minimum(s / distance_mm, 1.0)


class SimWorld:
    """MuJoCo model and data of one task, stepped under a lock.

    Moves run in the caller's thread; readers (the sensor) take :meth:`snapshot` under the
    same lock, so a live view and a running job can share the world.
    """

    def __init__(self, task: SimTask, config: PhysicsConfig | None = None, *,
                 pad_half_mm: tuple[float, float] = (16.0, 12.0), gel: GelBench | None = None,
                 history_s: float = 0.0, hold_dwell_s: float = 0.0):
        """Args:
            task: the object on the bench.
            config: physics settings.
            pad_half_mm: half the gel's size in x and y; the simulated rig makes it the
                camera's field of view, so every contact is seen.
            gel: the bench level's viscoelastic gel (a standard linear solid: part of the
                stiffness relaxes; where it ``yields``, an elastic foundation on a stiff mount,
                relaxing point by point, gel_bed.py); None: a purely elastic gel (the ideal level).
            history_s: keep this many seconds of past states for :meth:`snapshot_at` (a
                camera's latency); 0: none.
            hold_dwell_s: after a move is halted, the physics runs on this long with the
                carriage holding (time passes after a stop, so a delayed camera catches up).
        """
        self.task = task
        self.config = config or PhysicsConfig()
        self.bed: PatchBed | None = None
        pad_gel = gel  # the gel whose relaxation acts on the pad's spring
        self.model = mujoco.MjModel.from_xml_string(_world_xml(task, self.config, pad_half_mm, gel))
        if gel is not None and gel.yields:  # one contact per tile: the foundation's load, K x area x depth
            self.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MULTICCD
            self.bed = PatchBed(self.model, gel, pad_half_mm, task.object_body, task.gel_geoms)
            pad_gel = None  # the gel relaxes in the bed; the pad's spring is the stiff mount
        self.data = mujoco.MjData(self.model)
        self.lock = threading.RLock()
        jnt = self.model.joint
        self._stage_qadr = np.array([jnt(f"stage_{a}").qposadr[0] for a in "xyz"])
        self._stage_vadr = np.array([jnt(f"stage_{a}").dofadr[0] for a in "xyz"])
        self._gel_qadr = jnt("gel").qposadr[0]
        self._gel_vadr = jnt("gel").dofadr[0]
        self._gel_id = jnt("gel").id
        self._pad_geom = self.model.geom("pad").id
        gel_geoms = [self._pad_geom, *([] if self.bed is None else self.bed.ids)]  # what the objects touch
        self._is_gel_geom = np.isin(np.arange(self.model.ngeom), gel_geoms)
        self._gel_k = float(self.model.jnt_stiffness[self._gel_id])
        self._gel_stop_m = self.config.gel_travel_mm * MM
        # Standard linear solid: force = k q - f k s, where the dashpot's displacement s
        # follows q with the relaxation time; applied as the gel joint's spring reference.
        self._relax_fraction = pad_gel.relaxed_fraction if pad_gel is not None else 0.0
        self._relax_s = pad_gel.relaxation_s if pad_gel is not None else math.inf
        self._dashpot_m = 0.0
        self._history: deque | None = None
        if history_s > 0:
            self._history = deque(maxlen=int(math.ceil(history_s / (10 * self.config.timestep_s))) + 8)
        self._hold_dwell_s = hold_dwell_s
        task.bind(self.model, self.data)
        self.teleport_carriage(task.start_mm)  # never start with the gel inside the object

    # -- state ------------------------------------------------------------------------
    @property
    def sim_time_s(self) -> float:
        """Simulated seconds since the last :meth:`reset_data`."""
        return float(self.data.time)

    def carriage_mm(self) -> np.ndarray:
        """(3,) where the undeformed gel surface is, mm."""
        return self.data.qpos[self._stage_qadr] / MM

    @property
    def gel_stiffness_n_per_mm(self) -> float:
        """The gel's spring rate, N/mm: the pad's spring, or a yielding gel's foundation modulus
        over the most of it the object presses at once (``SimTask.gel_load_area_mm2``)."""
        if self.bed is None:
            return self.config.gel_stiffness_n_per_mm
        return min(self.bed.gel.foundation_modulus_n_mm3 * self.task.gel_load_area_mm2,
                   self.bed.gel.mount_stiffness_n_per_mm)

    def gel_compression_mm(self) -> float:
        """How far the gel is pushed in at its deepest point, mm (0 without contact); with a
        yielding gel, its deepest tile's depth plus the mount's give."""
        pad = max(0.0, float(self.data.qpos[self._gel_qadr]) / MM)
        if self.bed is None:
            return pad
        return pad + float(np.max(self.bed.depths_mm(self.data) + self.bed.relaxed_depth_mm(), initial=0.0))

    def force_n(self) -> float:
        """Total normal force on the gel (the simulated load cell), N.

        The pad's spring force; once the gel has bottomed out, plus what its backing (the
        joint's hard stop) carries, as a load cell behind the backing would read.
        """
        q = float(self.data.qpos[self._gel_qadr])
        force = max(0.0, (q - self._relax_fraction * self._dashpot_m) * self._gel_k)
        if q >= self._gel_stop_m:
            d = self.data
            rows = (d.efc_type[: d.nefc] == mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT) & (
                d.efc_id[: d.nefc] == self._gel_id)
            force += float(d.efc_force[: d.nefc][rows].sum())
        return force

    def reset_data(self) -> None:
        """Forget all dynamic state (velocities, solver warm starts) before a reset, so an
        episode depends only on its reset's seed, not on the episodes before it."""
        with self.lock:
            mujoco.mj_resetData(self.model, self.data)
            self._set_dashpot(0.0)
            if self.bed is not None:
                self.bed.reset(self.model)
            if self._history is not None:
                self._history.clear()
        self.teleport_carriage(self.task.start_mm)

    # -- motion -----------------------------------------------------------------------
    def teleport_carriage(self, position_mm) -> None:
        """Place the carriage without simulating the motion (resets only: lift first)."""
        with self.lock:
            pos = np.asarray(position_mm, dtype=float) * MM
            self.data.qpos[self._stage_qadr] = pos
            self.data.qvel[self._stage_vadr] = 0.0
            self.data.ctrl[:3] = pos
            self.data.qpos[self._gel_qadr] = 0.0
            self.data.qvel[self._gel_vadr] = 0.0
            mujoco.mj_forward(self.model, self.data)
            if self.bed is not None:
                self.bed.follow(self.model, self.data, self._bed_field_mm)

    def move(self, target_mm, stop: threading.Event | None = None, *, until: Callable[[], bool] | None = None,
             check_mm: float = math.inf, jog_feed_mm_min: float | None = None) -> bool:
        """Drive the carriage to ``target_mm`` along a straight line, then settle.

        Args:
            target_mm: (3,) where the undeformed gel surface should go, mm.
            stop: when set during the motion, the carriage holds where it is.
            until: called after every few physics steps (the carriage's target moving at
                most ``check_mm`` in between) and after the settling; when it returns True
                the carriage holds where it is. It runs outside the lock.
            check_mm: see ``until``.
            jog_feed_mm_min: None: the smooth point-to-point profile at the configured feed
                (every stage move). A feed: a jog, ramping at ``jog_accel_mm_s2`` and
                cruising at this feed (the studio's continuous jogs and probing).

        Returns:
            True when the move completed, False when ``stop`` or ``until`` halted it.
        """
        cfg = self.config
        start = self.data.ctrl[:3].copy()
        target = np.asarray(target_mm, dtype=float) * MM
        distance_mm = float(np.linalg.norm(target - start)) / MM
        speed_mm_s = cfg.feed_mm_min / 60.0
        duration_s = max(0.02, 1.5 * distance_mm / speed_mm_s) if distance_mm > 1e-9 else 0.0
        n_move = int(math.ceil(duration_s / cfg.timestep_s))
        profile = _smoothstep(np.arange(1, n_move + 1) / n_move) if n_move else np.zeros(0)
        per_step_mm = 1.5 * distance_mm / n_move if n_move else 0.0  # the smoothstep's steepest slope
        if jog_feed_mm_min is not None and distance_mm > 1e-9:
            profile = _trapezoid(distance_mm, jog_feed_mm_min / 60.0, cfg.jog_accel_mm_s2, cfg.timestep_s)
            n_move = len(profile)
            per_step_mm = jog_feed_mm_min / 60.0 * cfg.timestep_s
        n_settle = int(math.ceil(cfg.settle_s / cfg.timestep_s))
        path = start + (target - start) * profile[:, None]  # (n_move, 3): the servo's targets, step by step
        ctrl, model, data, step = self.data.ctrl, self.model, self.data, mujoco.mj_step
        wall_start = time.perf_counter()
        chunk = 10  # steps between lock releases, so readers are not starved
        if until is not None and n_move and per_step_mm > 0:
            chunk = max(1, int(min(chunk, check_mm / per_step_mm)))
        for i0 in range(0, n_move + n_settle, chunk):
            if stop is not None and stop.is_set():
                self._hold()
                return False
            with self.lock:
                i1 = min(i0 + chunk, n_move + n_settle)
                for i in range(i0, i1):
                    if i < n_move:
                        ctrl[:3] = path[i]
                    step(model, data)
                self._after_steps(i1 - i0)
            if until is not None and until():
                self._hold()
                return False
            if cfg.realtime:
                ahead_s = (i0 + chunk) * cfg.timestep_s - (time.perf_counter() - wall_start)
                if ahead_s > 0:
                    time.sleep(ahead_s)
        return True

    def _hold(self) -> None:
        """Stop the carriage where it is (its servo target becomes its position)."""
        with self.lock:
            self.data.ctrl[:3] = self.data.qpos[self._stage_qadr]
        if self._hold_dwell_s > 0:
            self.settle(self._hold_dwell_s)

    def settle(self, seconds: float) -> None:
        """Step the physics with the carriage holding still."""
        n = int(math.ceil(seconds / self.config.timestep_s))
        with self.lock:
            for i0 in range(0, n, 10):
                for _ in range(min(10, n - i0)):
                    mujoco.mj_step(self.model, self.data)
                self._after_steps(min(10, n - i0))

    def _after_steps(self, n_steps: int) -> None:
        """Bookkeeping every few physics steps (under the lock): the gel's relaxation, the history."""
        if self._relax_fraction > 0:
            q = float(self.data.qpos[self._gel_qadr])
            alpha = 1.0 - math.exp(-n_steps * self.config.timestep_s / self._relax_s)
            self._set_dashpot(self._dashpot_m + (q - self._dashpot_m) * alpha)
        if self.bed is not None:
            self.bed.update(self.model, self.data, self._bed_field_mm, n_steps * self.config.timestep_s)
        if self._history is not None:
            self._history.append((float(self.data.time), self.data.qpos.copy(), self.carriage_mm()))

    def _bed_field_mm(self, grid: PixelGrid, lower_mm: float) -> np.ndarray:
        """The object's penetration of the yielding gel's undeformed surface lowered by ``lower_mm``."""
        return self.task.bed_field_mm(self.data.qpos, self.carriage_mm() - np.array([0.0, 0.0, lower_mm]), grid)

    def save_state(self) -> tuple:
        """Everything the world's future depends on: MuJoCo's integration state (time, qpos,
        qvel, controls, warm start), the gel's dashpots and the state history. For :meth:`load_state`."""
        with self.lock:
            spec = mujoco.mjtState.mjSTATE_INTEGRATION
            mj = np.empty(mujoco.mj_stateSize(self.model, spec))
            mujoco.mj_getState(self.model, self.data, mj, spec)
            history = None if self._history is None else [(t, q.copy(), c.copy()) for t, q, c in self._history]
            bed = None if self.bed is None else self.bed.save_state(self.model)
            return mj, self._dashpot_m, history, bed

    def load_state(self, state: tuple) -> None:
        """Put the world in a :meth:`save_state` taken from this world or a twin of the same task and level."""
        mj, dashpot_m, history, bed = state
        with self.lock:
            if self.bed is not None:
                self.bed.load_state(self.model, bed)
            mujoco.mj_setState(self.model, self.data, mj, mujoco.mjtState.mjSTATE_INTEGRATION)
            mujoco.mj_forward(self.model, self.data)
            self._set_dashpot(dashpot_m)
            if self._history is not None:
                self._history.clear()
                self._history.extend((t, q.copy(), c.copy()) for t, q, c in history or [])

    def _set_dashpot(self, s_m: float) -> None:
        self._dashpot_m = s_m
        if self._relax_fraction > 0:
            self.model.qpos_spring[self._gel_qadr] = self._relax_fraction * s_m

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """A consistent (qpos, carriage_mm) copy for rendering outside the lock."""
        with self.lock:
            return self.data.qpos.copy(), self.carriage_mm()

    def snapshot_at(self, delay_s: float) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`snapshot`, of the state ``delay_s`` of simulated time ago (the newest kept
        state at or before then; the oldest kept one if the history is shorter)."""
        with self.lock:
            if self._history is None or delay_s <= 0 or not self._history:
                return self.data.qpos.copy(), self.carriage_mm()
            when = float(self.data.time) - delay_s
            chosen = self._history[0]
            for entry in self._history:
                if entry[0] > when + 1e-12:
                    break
                chosen = entry
            return chosen[1].copy(), chosen[2].copy()

    def pad_tangential_force_n(self) -> np.ndarray:
        """(2,) the x/y force that the objects exert on the gel's surface now, N (the pad's, or a
        yielding gel's tiles': the optics shear the imprint by it, gel_bench.py)."""
        d, m = self.data, self.model
        total = np.zeros(3)
        out = np.zeros(6)
        with self.lock:
            gel = self._is_gel_geom  # the pad, or a yielding gel's tiles
            for i in range(d.ncon):
                c = d.contact[i]
                if not (gel[c.geom1] or gel[c.geom2]) or c.efc_address < 0:  # not the gel's, or inactive
                    continue
                mujoco.mj_contactForce(m, d, i, out)
                f = c.frame.reshape(3, 3).T @ out[:3]  # world frame, along the contact's normal
                total += f if f[2] >= 0 else -f  # on the gel: objects below push it up
        return total[:2]
