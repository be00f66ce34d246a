"""Keeping in contact: the pieces data collection and controller runs share.

The guard for a rig (force where it has a load cell, else image deviation), the contact
test, pressing down until contact (in steps, or as one slow probing descent), and the z
window around first contact that every action keeps to: up to a ceiling above it (the
finger may leave the object and press again, as the paper's did), down to a floor below it.
Both ``data.collect.CollectConfig`` and ``control.episode.RunConfig`` are a
:class:`ContactProtocol` (the settings, validated once, here), so both protocols behave the
same way on the same rig.

:func:`guarded_stage` also serves anything else that moves a rig's stage (manual jogs in
the studio, scripts)::

    with open_rig("sim:die") as rig:
        stage = guarded_stage(rig, max_force_n=6.0)  # or guarded_stage(rig, collect_config)
        stage.move_by(0.0, 0.0, -5.0)  # ContactLimitError at 6 N, after backing off
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.rig.base import Rig
from tactile_studio.rig.guard import GuardedStage
from tactile_studio.rig.guard_config import DEFAULT_MAX_DEVIATION, DEFAULT_MAX_FORCE_N, GuardConfig, deviation
from tactile_studio.tasks import task_spec


@dataclass(frozen=True)
class ContactProtocol:
    """How an episode starts and which limits every action obeys: the settings data collection
    and controller runs share (each config is one of these, plus its own fields).

    Defaults follow the paper where it says (the +-6 mm actions), else sensible.
    """

    action_xy_mm: float = 6.0  # +- per step in x and y, as in the paper
    action_z_mm: float | None = None  # +- per step in z; None: the task's (tasks.py: 6 mm where a task needs a lift)
    press_depth_mm: tuple[float, float] = (0.3, 1.0)  # drawn per episode: press past first contact
    max_depth_mm: float = 1.4  # z stays at most this far below first contact (the force limit may stop it sooner)
    ceiling_mm: float | None = None  # z stays at most this far above first contact; None: the task's
    start_jitter_mm: float = 2.0  # random x/y offset of the start pose
    contact_step_mm: float = 0.2  # descent step while looking for contact
    contact_force_n: float = 0.05  # contact where a load cell reads above this...
    contact_deviation: float = 6.0  # ...or, without one, where the image deviates this much (levels)
    max_force_n: float = DEFAULT_MAX_FORCE_N  # the guard refuses further downward moves above this
    max_deviation: float = DEFAULT_MAX_DEVIATION  # the image-based guard limit (levels), for rigs without force

    def __post_init__(self) -> None:
        kind = type(self).__name__
        for name in ("action_xy_mm", "action_z_mm", "max_depth_mm", "ceiling_mm", "start_jitter_mm",
                     "contact_step_mm", "contact_force_n", "contact_deviation", "max_force_n", "max_deviation"):
            v = getattr(self, name)
            if v is None and name in ("action_z_mm", "ceiling_mm"):
                continue
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"{kind}.{name} must be a finite number >= 0, got {v!r}")
        value = self.press_depth_mm
        try:
            lo, hi = (float(v) for v in value)
        except (TypeError, ValueError):
            raise ConfigError(f"{kind}.press_depth_mm must be (low, high) in mm, got {value!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
            raise ConfigError(f"{kind}.press_depth_mm must be (low, high) with 0 <= low <= high, got {value!r}")

    def for_task(self, task: str | None):
        """This config with the task's z bound and ceiling where they are None (:mod:`tactile_studio.tasks`)."""
        if self.action_z_mm is not None and self.ceiling_mm is not None:
            return self
        spec = task_spec(task)
        return replace(self, action_z_mm=spec.action_z_mm if self.action_z_mm is None else self.action_z_mm,
                       ceiling_mm=spec.ceiling_mm if self.ceiling_mm is None else self.ceiling_mm)

    def check_travel(self, z_limits: tuple[float, float]) -> None:
        """Refuse, before anything moves, a z bound or a window the travel box cannot hold."""
        span = float(z_limits[1] - z_limits[0])
        if self.action_z_mm is None or self.ceiling_mm is None:
            raise ConfigError(f"{type(self).__name__}: resolve the task's z bound and ceiling with for_task() first")
        if self.action_z_mm > span:
            raise ConfigError(f"action_z_mm = {self.action_z_mm:g} mm is more than the travel box's whole z range "
                              f"({z_limits[0]:g} to {z_limits[1]:g} mm, {span:g} mm): lower it or widen the box's z")
        if self.ceiling_mm + self.max_depth_mm > span:
            raise ConfigError(f"a ceiling of {self.ceiling_mm:g} mm above first contact and a floor {self.max_depth_mm:g} mm "
                              f"below it need {self.ceiling_mm + self.max_depth_mm:g} mm of z travel; the box has "
                              f"{span:g} mm ({z_limits[0]:g} to {z_limits[1]:g}): lower ceiling_mm or widen the box's z")

    @property
    def bounds_mm(self) -> np.ndarray:
        """(3,) the +- bound of one action per axis, mm (after :meth:`for_task`)."""
        if self.action_z_mm is None:
            raise ConfigError(f"{type(self).__name__}: resolve the task's z bound with for_task() first")
        return np.array([self.action_xy_mm, self.action_xy_mm, self.action_z_mm])



def guarded_stage(rig: Rig, cfg: ContactProtocol | None = None, *, max_force_n: float | None = None,
                  max_deviation: float | None = None) -> GuardedStage:
    """The rig's stage behind the contact guard.

    The force limit applies where the rig measures force, the image limit everywhere.
    Sub-steps are derived from the rig's gel stiffness where it knows it (the simulator:
    a quarter of the force limit per sub-step), else the guard's default sub-step. Where the
    rig's stage is already guarded (a rig.toml's ``[guard]``, on by default) the two become one
    guard with the stricter limit of each, so the protocol's own handling of the limit (press
    less deep, carry on sideways) still runs and the rig's limits still hold.

    Args:
        rig: any rig.
        cfg: a protocol's settings (``CollectConfig``, ``RunConfig``) for the limits.
        max_force_n: the force limit, N (overrides ``cfg``; default 6 N).
        max_deviation: the image limit, levels (overrides ``cfg``; default 120).
    """
    if max_force_n is None:
        max_force_n = cfg.max_force_n if cfg is not None else DEFAULT_MAX_FORCE_N
    if max_deviation is None:
        max_deviation = cfg.max_deviation if cfg is not None else DEFAULT_MAX_DEVIATION
    stage = rig.stage
    own = stage.config if isinstance(stage, GuardedStage) else None  # the rig's own guard (rig.toml)
    force_n = rig.force_n if rig.force_n() is not None else (stage.force_n if own is not None else None)
    guard = GuardConfig(max_deviation=max_deviation, max_force_n=max_force_n if force_n is not None else None,
                        gel_stiffness_n_per_mm=rig.gel_stiffness_n_per_mm)
    if own is not None:  # one guard, the stricter limits of both
        guard, stage = _stricter(guard, own), stage.stage
    return GuardedStage(stage, rig.sensor, guard, force_n=force_n)


def _stricter(protocol: GuardConfig, own: GuardConfig) -> GuardConfig:
    """The protocol's guard within the rig's own (``[guard]`` in rig.toml): the lower of each limit
    (the protocol has a force limit wherever a force is known), the rig's sub-step and measure."""
    forces = [v for v in (protocol.max_force_n, own.max_force_n) if v is not None]
    return GuardConfig(max_deviation=min(protocol.max_deviation, own.max_deviation),
                       max_force_n=min(forces) if protocol.max_force_n is not None else None, step_mm=own.step_mm,
                       gel_stiffness_n_per_mm=own.gel_stiffness_n_per_mm or protocol.gel_stiffness_n_per_mm,
                       force_step_fraction=own.force_step_fraction, release_fraction=own.release_fraction,
                       percentile=own.percentile)


def in_contact(rig: Rig, background: np.ndarray, cfg: ContactProtocol, frame: np.ndarray | None = None) -> bool:
    """The protocol's contact test: the load cell where there is one, else the image."""
    force = rig.force_n()
    if force is not None:
        return force >= cfg.contact_force_n
    frame = rig.sensor.read() if frame is None else frame
    return deviation(frame, background) >= cfg.contact_deviation


def press_to_contact(stage: GuardedStage, touching: Callable[[], bool], cfg: ContactProtocol,
                     check: Callable[[], None] | None = None) -> float:
    """Step down by ``cfg.contact_step_mm`` until ``touching()``; returns the z of first contact.

    ``check`` runs before each step (a cancel flag may raise there).
    """
    limits = stage.limits
    while not touching():
        if check is not None:
            check()
        here = np.asarray(stage.position_mm)
        if here[2] - cfg.contact_step_mm < limits.z_mm[0]:
            raise RecordingError(f"no contact found down to z={here[2]:.2f} mm: is the object under the sensor?")
        stage.move_by(0.0, 0.0, -cfg.contact_step_mm)
    return float(stage.position_mm[2])


def contact_test(rig: Rig, *, force_n: float, deviation_levels: float) -> Callable[[], bool]:
    """The contact test as a callable: the load cell reads at least ``force_n`` where the rig
    has one, else the image deviates at least ``deviation_levels`` from the background."""
    if rig.force_n() is not None:
        return lambda: (rig.force_n() or 0.0) >= force_n
    background = rig.sensor.background()
    return lambda: deviation(rig.sensor.read(), background) >= deviation_levels


PROBE_RESOLUTION_MM = 0.05  # a probing descent checks for contact at least this often
# A probe's contact holds on this many checks in a row: a contact persists as the descent goes on,
# a jolt does not. A load cell reads the carriage's acceleration too as a descent begins (the
# bench level's yielding gel, its mount 0.5 kg on 50 N/mm: 0.085 N at the first check, over the
# 0.05 N contact test, 0.03 at the second, then 0), and took a start in air for a touch.
PROBE_CONFIRM_CHECKS = 2


def lower_until_contact(stage: GuardedStage, touching: Callable[[], bool], *, feed_mm_min: float,
                        cancel: Callable[[], bool] | None = None,
                        resolution_mm: float = PROBE_RESOLUTION_MM) -> float | None:
    """Probe: one slow, continuous descent under the guard until ``touching()`` holds on
    :data:`PROBE_CONFIRM_CHECKS` checks in a row, then stop there.

    The descent is a single jog toward the bottom of the travel (see
    :meth:`GuardedStage.jog_watched`), checked at least every ``resolution_mm``.

    Returns:
        The z of contact, mm; None when the bottom of the travel was reached without contact
        or ``cancel()`` ended the descent.

    Raises:
        ContactLimitError: the guard's limit came before ``touching()`` (a set force above
            the guard's force limit, say); the stage has backed off.
    """
    if touching():
        return float(stage.position_mm[2])
    found: list[bool] = []
    in_a_row = 0

    def stop_when() -> bool:
        nonlocal in_a_row
        if cancel is not None and cancel():
            return True
        in_a_row = in_a_row + 1 if touching() else 0
        if in_a_row >= PROBE_CONFIRM_CHECKS:
            found.append(True)
            return True
        return False

    here = np.asarray(stage.position_mm, dtype=float)
    stage.jog_watched(here[0], here[1], stage.limits.z_mm[0], feed_mm_min=feed_mm_min, stop_when=stop_when,
                      every_mm=resolution_mm)
    return float(stage.position_mm[2]) if found else None


class ZWindow:
    """The z range around first contact that every action keeps to: from ``max_depth_mm`` below
    it (the guard's force limit usually stops a press first) up to ``ceiling_mm`` above it, where
    the finger is off the object. Nothing keeps the finger pressed: a run or an episode may lift
    off and press again, as the paper's did, and an object that drops away (a ball rolling off
    the finger) is lost unless the controller follows it.

    Args:
        z_contact_mm: the z of first contact.
        cfg: the protocol's settings (after :meth:`ContactProtocol.for_task`; its
            :meth:`~ContactProtocol.check_travel` ran before the first move).
        z_limits: the stage's z travel, mm.

    Raises:
        ConfigError: the ceiling lies above the travel box (a clear error before the first action).
    """

    def __init__(self, z_contact_mm: float, cfg: ContactProtocol, z_limits: tuple[float, float]):
        z_contact = float(z_contact_mm)
        self.hi = z_contact + cfg.ceiling_mm
        if self.hi > z_limits[1] + 1e-9:
            raise ConfigError(f"the ceiling, {cfg.ceiling_mm:g} mm above first contact at z={z_contact:.2f} mm, "
                              f"lies above the travel box's top (z={z_limits[1]:g} mm): lower ceiling_mm or raise "
                              "the box's z limit")
        self.lo = max(float(z_limits[0]), z_contact - cfg.max_depth_mm)

    def clip(self, z_mm: float) -> float:
        return float(np.clip(z_mm, self.lo, self.hi))
