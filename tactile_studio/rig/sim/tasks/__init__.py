"""The simulated tasks: ball, stick and die.

Each simulated object is a :class:`SimTask` in its own module, registered here by name;
its per-task numbers (episode length, horizon, baseline tuning...) are in
:mod:`tactile_studio.tasks`.
"""

import importlib

from tactile_studio.rig.sim.bench import BenchEffects
from tactile_studio.rig.sim.tasks.base import PixelGrid, SimTask

# name -> "module:class" of the task's physics, imported when a rig of it is opened
REGISTRY = {
    "ball": "tactile_studio.rig.sim.tasks.ball:BallTask",
    "stick": "tactile_studio.rig.sim.tasks.stick:StickTask",
    "die": "tactile_studio.rig.sim.tasks.die:DieTask",
}


def make_task(name: str, effects: BenchEffects | None = None) -> SimTask:
    """A fresh task object by name (see :data:`REGISTRY`); ``effects``: the bench level's
    (the task takes its own part where that effect is on; None where it has none), None:
    the ideal level."""
    if name not in REGISTRY:
        raise ValueError(f"unknown simulated task {name!r}; valid tasks are {', '.join(REGISTRY)}")
    module, cls = REGISTRY[name].split(":")
    task_class = getattr(importlib.import_module(module), cls)
    return task_class(None if effects is None else effects.part(name))


__all__ = ["REGISTRY", "PixelGrid", "SimTask", "make_task"]
