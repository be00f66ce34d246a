"""The simulated tasks: ball, stick and die."""

from tactile_studio.rig.sim.bench import BenchEffects
from tactile_studio.rig.sim.tasks.base import PixelGrid, SimTask


def make_task(name: str, effects: BenchEffects | None = None) -> SimTask:
    """A fresh task object by name (``ball``, ``stick``, ``die``); ``effects``: the bench
    level's (the task takes its own part where that effect is on), None: the ideal level."""
    def part(effect: str):
        return None if effects is None else effects.part(effect)

    if name == "ball":
        from tactile_studio.rig.sim.tasks.ball import BallTask

        return BallTask(part("ball"))
    if name == "stick":
        from tactile_studio.rig.sim.tasks.stick import StickTask

        return StickTask(part("stick"))
    if name == "die":
        from tactile_studio.rig.sim.tasks.die import DieTask

        return DieTask(part("die"))
    raise ValueError(f"unknown simulated task {name!r}; valid tasks are ball, stick, die")


__all__ = ["PixelGrid", "SimTask", "make_task"]
