"""What each task is, in one place: the per-task numbers every layer reads.

A leaf module (it imports only ``errors``): collection, training, the planners, the
baseline, the benchmark and the studio's 3D view all take their per-task values from
:func:`task_spec`, and an unknown task name is a :class:`~tactile_studio.errors.ConfigError`.
The physics of a simulated object lives in ``rig/sim/tasks/<name>.py`` (registered in
``rig/sim/tasks/__init__.py``); adding a fourth object is those two files and a spec here
(docs/architecture.md walks through it).

Where the numbers come from: the authors' configs (episode length, context, horizon), the
paper's Table 1, and the centroid baseline's grid search on held-out goals per simulator
level (docs/control.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from tactile_studio.errors import ConfigError


@dataclass(frozen=True)
class CentroidTuning:
    """The centroid baseline's tuned settings on one simulator level."""

    sign: int  # fixed step: +1 along the image error, -1 against it
    step_mm: float  # fixed step: the x/y step length
    gain_mm_per_px: float  # proportional: signed step per model pixel of centroid error


@dataclass(frozen=True)
class TrainRecipe:
    """How the task's bundled bench-level model was trained (``tactile-studio train`` options)."""

    config: str  # predictor config: fast | sharp (model/predictor.py)
    steps: int
    lr_decay_steps: int  # the last this-many steps anneal the lr


@dataclass(frozen=True)
class ViewLook:
    """How the studio's 3D view draws the object (sizes in mm, colours RGB 0-255)."""

    kind: str  # "ball" (a sphere in a bowl), "stick" (a cap on a shaft), "die" (the d20 mesh), "none";
    # any other: a 6 mm marker box at the object's pose (studio/stage3d.py draws the kinds)
    color: tuple[int, int, int] = (200, 205, 215)


@dataclass(frozen=True)
class TaskSpec:
    """One task's numbers.

    Attributes:
        name: the task's name in specs (``sim:<name>``), datasets, models and runs.
        label: how a table heads it.
        episode_actions: actions per collected episode (the authors' configs: 15, 15, 18).
        context: frames the predictor is conditioned on (the authors': 2, 2, 3).
        sequence: context + predicted frames of a training window.
        horizon: the planner's horizon, in steps (the authors' H x action repeat 3).
        metric: ``"l2"`` (median final centroid distance, mm) or ``"face"`` (the goal face on top).
        paper: the paper's Table 1 for this task: ``{"mpc": ..., "centroid": ...}`` (mm or success).
        centroid: the baseline's tuning per simulator level (``bench``, ``ideal``, ``plate``).
        goal_repositions: per level, how many lift-reposition-press cycles a benchmark goal may
            take (the stick on the bench and the plate levels: a deflection in a new direction
            needs a lift).
        action_z_mm: the +- bound of one action in z, mm, in data collection and in every run:
            the paper's 6 mm where the task needs a lift (the stick, whose deflection in a new
            direction takes one; the die, pressed again on another part of a face); the ball's
            0.5 (the paper's ball runs moved 0-0.4 mm in z).
        ceiling_mm: how far above first contact the finger may go, mm: a lift clears the object
            (the stick's cap rises by at most 0.7 mm as its springs centre it), and no further.
        view: the 3D view's look.
        recipe: how its bundled bench-level model was trained (``tactile-studio reproduce`` trains so).
    """

    name: str
    label: str
    episode_actions: int
    context: int
    sequence: int
    horizon: int
    metric: str
    paper: dict
    centroid: dict[str, CentroidTuning]
    view: ViewLook
    goal_repositions: dict[str, tuple[int, int]] = field(default_factory=dict)
    recipe: TrainRecipe = TrainRecipe("fast", 4000, 1500)
    action_z_mm: float = 0.5
    ceiling_mm: float = 0.5

    def tuning(self, level: str) -> CentroidTuning:
        """The centroid baseline's settings on ``level``."""
        try:
            return self.centroid[level]
        except KeyError:
            raise ConfigError(f"no centroid tuning for the {self.name} task on the {level!r} level; "
                              f"tuned levels: {', '.join(self.centroid)}") from None

    def repositions(self, level: str | None) -> tuple[int, int]:
        """(min, max) lift-reposition-press cycles of a benchmark goal on ``level``."""
        return self.goal_repositions.get(level or "", (0, 0))


TASKS: dict[str, TaskSpec] = {spec.name: spec for spec in (
    TaskSpec(
        name="ball", label="ball: median L2 [mm]", episode_actions=15, context=2, sequence=15, horizon=15,
        metric="l2", paper={"mpc": 2.10, "centroid": 2.97},
        centroid={"ideal": CentroidTuning(-1, 0.5, -1.0), "bench": CentroidTuning(-1, 0.5, -1.5),
                  "plate": CentroidTuning(-1, 0.5, -1.0)},
        view=ViewLook("ball", (200, 205, 215)), recipe=TrainRecipe("sharp", 2500, 1000)),
    TaskSpec(
        name="stick", label="analog stick: median L2 [mm]", episode_actions=15, context=2, sequence=15, horizon=15,
        metric="l2", paper={"mpc": 5.31, "centroid": 8.86},
        centroid={"ideal": CentroidTuning(-1, 0.5, -0.5), "bench": CentroidTuning(-1, 0.5, -0.25),
                  "plate": CentroidTuning(-1, 0.5, -0.25)},
        view=ViewLook("stick", (60, 60, 66)), goal_repositions={"bench": (0, 1), "plate": (0, 1)},
        action_z_mm=6.0, ceiling_mm=2.0),
    TaskSpec(
        name="die", label="die: success", episode_actions=18, context=3, sequence=18, horizon=18,
        metric="face", paper={"mpc": 0.866, "centroid": 0.466},
        centroid={"ideal": CentroidTuning(-1, 0.5, -0.25), "bench": CentroidTuning(-1, 0.5, -0.25),
                  "plate": CentroidTuning(-1, 2.0, -0.25)},
        view=ViewLook("die", (235, 235, 225)), recipe=TrainRecipe("fast", 2500, 1000),
        action_z_mm=6.0, ceiling_mm=2.0),
)}
TASK_NAMES: tuple[str, ...] = tuple(TASKS)

# A rig whose task is not named (hardware with an unknown object): collection, training and
# planning fall back to these generic numbers (the ball's, the shortest episodes).
GENERIC = TaskSpec(
    name="", label="median L2 [mm]", episode_actions=15, context=2, sequence=15, horizon=15, metric="l2",
    paper={}, centroid=TASKS["ball"].centroid, view=ViewLook("none"))


def task_spec(name: str | None) -> TaskSpec:
    """The spec of task ``name``; None (a rig with no task named): :data:`GENERIC`.

    Raises:
        ConfigError: an unknown task name (the message lists the known ones).
    """
    if name is None or name == "":
        return GENERIC
    try:
        return TASKS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown task {name!r}; the tasks are {', '.join(TASK_NAMES)}") from None


def check_task(name: str) -> str:
    """``name`` if it is a known task, else a ConfigError naming the known ones."""
    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; the tasks are {', '.join(TASK_NAMES)}")
    return name
