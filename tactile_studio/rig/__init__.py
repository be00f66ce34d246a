"""The hardware boundary: stages, tactile sensors, rigs, and the simulated rig.

The public scripting API::

    from tactile_studio.rig import open_rig

    with open_rig("sim:ball") as rig:
        rig.stage.move_by(0.0, 0.0, -1.0)
        frame = rig.sensor.read()  # RGB uint8 (240, 320, 3)
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

# Names are loaded on first use (PEP 562), so that importing one driver (``rig.grbl`` for
# ``tactile-studio stage``) does not load the simulator's registry or OpenCV with it.
_HOMES = {
    "MODEL_SIZE": "base", "GroundTruth": "base", "JoggingStage": "base", "Limits": "base", "Rig": "base",
    "Stage": "base", "TactileSensor": "base", "WatchedStage": "base",
    "SIM_SPECS": "factory", "SIM_TASKS": "factory", "open_rig": "factory", "parse_sim_spec": "factory",
    "sim_spec": "factory", "to_model_image": "images",
}

if TYPE_CHECKING:
    from tactile_studio.rig.base import (
        MODEL_SIZE,
        GroundTruth,
        JoggingStage,
        Limits,
        Rig,
        Stage,
        TactileSensor,
        WatchedStage,
    )
    from tactile_studio.rig.factory import SIM_SPECS, SIM_TASKS, open_rig, parse_sim_spec, sim_spec
    from tactile_studio.rig.images import to_model_image


def __getattr__(name: str):
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{home}"), name)
    globals()[name] = value  # the next look-up is a plain one
    return value


__all__ = [
    "MODEL_SIZE",
    "SIM_SPECS",
    "SIM_TASKS",
    "GroundTruth",
    "JoggingStage",
    "Limits",
    "Rig",
    "Stage",
    "TactileSensor",
    "WatchedStage",
    "open_rig",
    "parse_sim_spec",
    "sim_spec",
    "to_model_image",
]


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
