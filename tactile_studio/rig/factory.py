"""``open_rig(spec)``: the one way to open a rig from a spec string."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tactile_studio.errors import RigSpecError
from tactile_studio.rig.base import Rig

SIM_TASKS = ("ball", "stick", "die")
SIM_SPECS = tuple(f"sim:{task}" for task in SIM_TASKS)


def open_rig(spec: str = "sim:ball", *, seed: int | np.random.Generator | None = 0) -> Rig:
    """Open a rig.

    Args:
        spec: ``sim:ball``, ``sim:stick`` or ``sim:die`` for the simulated rig, or the path
            of a ``rig.toml`` describing a real (or partly simulated) rig; see docs/real-rig.md.
        seed: seeds the simulator's resets and sensor noise (ignored by hardware).

    Returns:
        A :class:`Rig`; use it as a context manager so the devices are released.

    Raises:
        RigSpecError: the spec names nothing we can open; the message lists the valid ones.
        ConfigError: the rig.toml is invalid (the message names the key); nothing was opened.
    """
    if not isinstance(spec, str):
        raise RigSpecError(f"a rig spec must be a string such as 'sim:ball', got {spec!r}")
    text = spec.strip()
    if text in SIM_SPECS:
        from tactile_studio.rig.sim.rig import open_sim_rig

        return open_sim_rig(text.split(":", 1)[1], seed=seed)
    if text.endswith(".toml"):
        path = Path(text).expanduser()
        if not path.is_file():
            raise RigSpecError(f"rig file {spec!r} does not exist")
        from tactile_studio.rig.config import open_rig_from_toml

        return open_rig_from_toml(path, seed=seed)
    raise RigSpecError(f"unknown rig spec {spec!r}; valid specs are: {', '.join(SIM_SPECS)}, or path/to/rig.toml")
