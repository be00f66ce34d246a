"""``open_rig(spec)``: the one way to open a rig from a spec string."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tactile_studio.errors import RigSpecError
from tactile_studio.rig.base import Rig
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL, LEVELS, check_level
from tactile_studio.rig.sim.tasks import REGISTRY

SIM_TASKS = tuple(REGISTRY)  # the objects the simulator has
SIM_SPECS = tuple(f"sim:{task}" for task in SIM_TASKS)  # each at the default level; add ``:ideal`` or ``:bench``


def parse_sim_spec(spec: str) -> tuple[str, str] | None:
    """``(task, level)`` of a simulated rig's spec (``sim:ball`` -> ``("ball", "bench")``,
    ``sim:ball:ideal`` -> ``("ball", "ideal")``); None for anything else (a rig.toml).

    Raises:
        RigSpecError: a ``sim:`` spec with an unknown task or level (the message lists them).
    """
    if not isinstance(spec, str) or not spec.strip().startswith("sim:"):
        return None
    parts = spec.strip().split(":")
    if len(parts) not in (2, 3) or parts[1] not in SIM_TASKS:
        raise RigSpecError(f"unknown rig spec {spec!r}; valid specs are {', '.join(SIM_SPECS)} (or sim:TASK:LEVEL "
                           f"with TASK one of {', '.join(SIM_TASKS)} and LEVEL one of {', '.join(LEVELS)}), "
                           "or path/to/rig.toml")
    level = check_level(parts[2]) if len(parts) == 3 else DEFAULT_LEVEL
    return parts[1], level


def sim_spec(task: str, level: str) -> str:
    """The canonical spec of a simulated rig, level included (what recordings store)."""
    return f"sim:{task}:{level}"


def open_rig(spec: str = "sim:ball", *, seed: int | np.random.Generator | None = 0) -> Rig:
    """Open a rig.

    Args:
        spec: ``sim:ball``, ``sim:stick`` or ``sim:die`` for the simulated rig (at the
            default level; ``sim:ball:ideal`` or ``sim:ball:bench`` to choose, see
            :mod:`tactile_studio.rig.sim.bench`), or the path of a ``rig.toml`` describing a
            real (or partly simulated) rig; see docs/real-rig.md.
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
    sim = parse_sim_spec(text)
    if sim is not None:
        from tactile_studio.rig.sim.rig import open_sim_rig

        return open_sim_rig(sim[0], level=sim[1], seed=seed)
    if text.endswith(".toml"):
        path = Path(text).expanduser()
        if not path.is_file():
            raise RigSpecError(f"rig file {spec!r} does not exist")
        from tactile_studio.rig.rig_build import open_rig_from_toml

        return open_rig_from_toml(path, seed=seed)
    raise RigSpecError(f"unknown rig spec {spec!r}; valid specs are: {', '.join(SIM_SPECS)} "
                       f"(optionally :bench, :ideal or :plate), or path/to/rig.toml")
