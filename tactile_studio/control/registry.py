"""Build any controller by name: the one place the CLI, the benchmark and the studio get one.

The controllers:

- ``mpc``: tactile MPC with the paper's planner (CEM on the pixel cost);
- ``mpc_plus``: the same with gradient refinement, an effort penalty and offset correction
  (:data:`~tactile_studio.control.MPC_PLUS`; not in the paper);
- ``centroid``: the paper's baseline, a fixed step along the pressure-centroid error;
- ``centroid_p``: a proportional centroid controller (not in the paper);
- ``oracle`` (simulated rigs only, an extra row, never the headline): the paper's planner with
  the simulator itself as the model (:mod:`tactile_studio.control.oracle`), at a smaller budget.

Every front end builds its controller with :func:`build_controller` from the same defaults
(:class:`~tactile_studio.control.mpc.MPCConfig`, the task's tuning in
:mod:`tactile_studio.tasks`), changing only what its user changed
(:class:`PlannerOverrides`); it gets its model from :func:`load_model`, which refuses a
model trained for another task, and its torch threads from :func:`planning_threads`.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tactile_studio.control import MPC_PAPER, MPC_PLUS, Controller
from tactile_studio.control.centroid import CentroidConfig, CentroidController
from tactile_studio.errors import ConfigError

CONTROLLERS = ("mpc", "mpc_plus", "centroid", "centroid_p")  # the benchmark's rows by default
MPC_CONTROLLERS = ("mpc", "mpc_plus")  # those that need a model
ALL_CONTROLLERS = (*CONTROLLERS, "oracle")  # and the oracle, on request
PLANNERS = (*MPC_CONTROLLERS, "oracle")  # those that plan with CEM
BUNDLED_CHOICE = "bundled"  # a model argument meaning: the bundled model of the rig's task and level


def check_controller(name: str) -> str:
    """``name`` if it is a controller, else a ConfigError listing them."""
    if name not in ALL_CONTROLLERS:
        raise ConfigError(f"unknown controller {name!r}; the controllers are {', '.join(ALL_CONTROLLERS)}")
    return name


@dataclass(frozen=True)
class PlannerOverrides:
    """What a user changed of the planner's defaults; None keeps the default."""

    samples: int | None = None  # CEM samples per iteration (the elites shrink to at most half of them)
    iterations: int | None = None  # CEM iterations
    noise_beta: float | None = None  # CEM's coloured-noise exponent
    warm_start: bool | None = None  # start CEM from the shifted previous plan
    refine_steps: int | None = None  # Adam steps polishing CEM's best plans
    action_penalty: float | None = None  # control-effort penalty
    offset_correction: bool | None = None  # output-disturbance correction


def mpc_config(name: str, overrides: PlannerOverrides | None = None, *, base=None, plus: dict | None = None):
    """The planner config of ``mpc``, ``mpc_plus`` or ``oracle``.

    Args:
        name: ``mpc`` (the paper's planner: :data:`MPC_PAPER`'s fields), ``mpc_plus``
            (:data:`MPC_PLUS`'s, or ``plus``'s where given) or ``oracle`` (the paper's planner
            at :data:`~tactile_studio.control.oracle.ORACLE_BUDGET`).
        overrides: the user's changes, applied last.
        base: the config the fields go into (default ``MPCConfig()``).
    """
    from tactile_studio.control.mpc import MPCConfig

    if name not in PLANNERS:
        raise ConfigError(f"{name!r} is not a planner; the planners are {', '.join(PLANNERS)}")
    fields = dict(MPC_PLUS if plus is None else plus) if name == "mpc_plus" else dict(MPC_PAPER)
    config = dataclasses.replace(base if base is not None else MPCConfig(), **fields)
    if name == "oracle":
        from tactile_studio.control.oracle import ORACLE_BUDGET

        samples = ORACLE_BUDGET["samples"]
        config = config.overridden(cem={**ORACLE_BUDGET, "elites": min(config.cem.elites, max(2, samples // 2))})
    o = overrides or PlannerOverrides()
    cem = {"samples": o.samples, "iterations": o.iterations, "noise_beta": o.noise_beta}
    if o.samples is not None:
        cem["elites"] = min(config.cem.elites, max(2, int(o.samples) // 2))
    return config.overridden(warm_start=o.warm_start, refine_steps=o.refine_steps, action_penalty=o.action_penalty,
                             offset_correction=o.offset_correction, cem=cem)


def centroid_config(name: str, task: str | None, level: str | None, *, step_mm: float | None = None,
                    gain_mm_per_px: float | None = None) -> CentroidConfig:
    """The config of ``centroid`` (fixed step; ``step_mm`` signed: sign x length) or ``centroid_p``
    (proportional; ``gain_mm_per_px``), the task's tuning on ``level`` for what is not given."""
    if name == "centroid":
        over = {} if step_mm is None else {"sign": 1 if step_mm > 0 else -1, "step_mm": abs(step_mm)}
        return CentroidConfig.for_task(task, mode="fixed", level=level, **over)
    if name == "centroid_p":
        over = {} if gain_mm_per_px is None else {"gain_mm_per_px": gain_mm_per_px}
        return CentroidConfig.for_task(task, mode="proportional", level=level, **over)
    raise ConfigError(f"no centroid controller named {name!r}; they are centroid, centroid_p")


def build_controller(name: str, *, task: str | None, level: str | None = None, predictor=None,
                     rng: np.random.Generator | None = None, mpc=None, centroid_step_mm: float | None = None,
                     centroid_gain_mm_per_px: float | None = None, rig=None) -> Controller:
    """The controller ``name`` for ``task`` on a simulator ``level`` (None: hardware, tuned as the bench).

    Args:
        predictor: the model (``mpc``, ``mpc_plus``; :func:`load_model`).
        rng: CEM's generator (``mpc``, ``mpc_plus``).
        mpc: the planner config (default :func:`mpc_config` of ``name``).
        centroid_step_mm, centroid_gain_mm_per_px: see :func:`centroid_config`.
        rig: the simulated rig the run drives (``oracle``: it plans with that rig's physics).
    """
    check_controller(name)
    if name == "oracle":
        from tactile_studio.control.oracle import oracle_controller

        if rig is None:
            raise ConfigError("the oracle plans with the simulator the run drives: it needs the rig")
        return oracle_controller(rig, mpc if mpc is not None else mpc_config("oracle"), rng=rng, task=task)
    if name in MPC_CONTROLLERS:
        from tactile_studio.control.mpc import TactileMPC

        if predictor is None:
            raise ConfigError(f"the {name} controller needs a model (--model)")
        return TactileMPC(predictor, mpc if mpc is not None else mpc_config(name), rng=rng, task=task)
    return CentroidController(centroid_config(name, task, level, step_mm=centroid_step_mm,
                                              gain_mm_per_px=centroid_gain_mm_per_px))


def resolve_model(model: str | Path | None, task: str | None, level: str | None = None) -> str | Path:
    """What ``--model`` (or the studio's model choice) names, as :func:`load_model` takes it.

    None or ``"bundled"``: the bundled model of ``task`` on ``level``; a bundled name (``ball``,
    ``stick-ideal``...): that one, refused when it was trained for another task than ``task``;
    anything else: a checkpoint path or a model directory holding ``model.pt``, which must exist.

    Raises:
        ConfigError: no such model, no task to choose a bundled model for, or a bundled model
            of another task.
    """
    from tactile_studio.model.checkpoint import BUNDLED, bundled_name, bundled_task
    from tactile_studio.model.checkpoint import resolve_model as checkpoint_path

    if model is None or model == BUNDLED_CHOICE:
        if task is None:
            raise ConfigError("this rig names no task, so there is no bundled model to choose: give a model "
                              "(--model path/to/model.pt), or name the task in rig.toml")
        model = bundled_name(task, level)
        if model not in BUNDLED:
            raise ConfigError(f"no bundled model for the {task} task: train one and give its path")
    if isinstance(model, str) and model in BUNDLED:
        if task is not None and bundled_task(model) != task:
            raise ConfigError(f"the bundled {model!r} model was trained on the {bundled_task(model)} task; this rig's "
                              f"task is {task}: use --model {bundled_name(task, level)} (or leave --model out)")
        if not checkpoint_path(model).is_file():
            raise ConfigError(f"the bundled {model} model is not shipped in this install: train one and give its path")
        return model
    path = checkpoint_path(Path(model))
    if not path.is_file():
        raise ConfigError(f"no model at {path}: train one, or give a checkpoint file, a model directory holding "
                          "model.pt, or a bundled name (ball, stick, die)")
    return Path(model)


def load_model(model: str | Path | None, task: str | None, level: str | None = None):
    """The predictor :func:`resolve_model` names, refused when it was trained for another task
    or on frames of another size."""
    from tactile_studio.model.checkpoint import load_predictor
    from tactile_studio.rig import MODEL_SIZE

    return load_predictor(resolve_model(model, task, level), task=task, image_size=MODEL_SIZE)


@contextlib.contextmanager
def planning_threads(threads: int | None = None):
    """Torch intra-op threads for planning (None: :func:`~tactile_studio.control.mpc.default_threads`:
    1 on a machine with <= 2 cores), restored afterwards; yields the count set."""
    import torch

    from tactile_studio.control.mpc import set_threads

    before = torch.get_num_threads()
    try:
        yield set_threads(threads)
    finally:
        torch.set_num_threads(before)
