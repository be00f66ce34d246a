"""The simulated tasks: ball, stick and die."""

from tactile_studio.rig.sim.tasks.base import PixelGrid, SimTask


def make_task(name: str) -> SimTask:
    """A fresh task object by name (``ball``, ``stick``, ``die``)."""
    if name == "ball":
        from tactile_studio.rig.sim.tasks.ball import BallTask

        return BallTask()
    if name == "stick":
        from tactile_studio.rig.sim.tasks.stick import StickTask

        return StickTask()
    if name == "die":
        from tactile_studio.rig.sim.tasks.die import DieTask

        return DieTask()
    raise ValueError(f"unknown simulated task {name!r}; valid tasks are ball, stick, die")


__all__ = ["PixelGrid", "SimTask", "make_task"]
