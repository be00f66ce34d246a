"""The hardware boundary: stages, tactile sensors, rigs, and the simulated rig.

The public scripting API::

    from tactile_studio.rig import open_rig

    with open_rig("sim:ball") as rig:
        rig.stage.move_by(0.0, 0.0, -1.0)
        frame = rig.sensor.read()  # RGB uint8 (240, 320, 3)
"""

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
