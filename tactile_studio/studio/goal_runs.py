"""A run toward a goal from the studio: its goal, its live film strip, its record.

The body the MPC and centroid jobs (:mod:`tactile_studio.studio.job_defs`) share: the goal
with what the studio knows of it (:func:`load_run_goal`), the run itself through the one
runner (:func:`tactile_studio.control.episode.run_episode`, which handles Cancel and STOP),
progress with the live strip and the cost plot, and the run directory.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tactile_studio.control.records import edge_note
from tactile_studio.errors import ConfigError, RecordingError

log = logging.getLogger(__name__)

LIVE_COLS = 3  # tiles per row of the live strip: ~120 px each at the panel's width, labels readable
LIVE_ACTUAL_FRAMES = LIVE_COLS  # the real frames so far: the newest row of them


def _free_run_dir(run_dir: Path) -> Path:
    """``run_dir``, or ``run_dir-2``, ``-3``... when it is taken (two runs started within a second)."""
    run_dir = Path(run_dir)
    candidate, n = run_dir, 1
    while candidate.exists():
        n += 1
        candidate = run_dir.with_name(f"{run_dir.name}-{n}")
    return candidate


@dataclass(frozen=True)
class RunGoal:
    """A goal as a run takes it: the image, what the studio knows of it, and its ground truth."""

    image: np.ndarray  # RGB uint8 (H, W, 3)
    info: dict  # name, source, task, rig, time: the run's ``info["goal"]``
    truth: dict | None  # the simulator's truth at capture (the goal's sidecar), None when unknown


def load_run_goal(rig, goal_path: Path) -> RunGoal:
    """The goal at ``goal_path`` with its sidecar (a studio goal), for a run on ``rig``.

    Raises:
        ConfigError: the goal belongs to another task than the rig's (a ball goal on the stick),
            or the image cannot be a frame of this sensor.
        RecordingError: the image is missing or refused.
    """
    from tactile_studio.control.goals import GoalStore
    from tactile_studio.errors import RecordingError

    goal_path = Path(goal_path)
    image = _load_goal(rig, goal_path)
    try:
        goal = GoalStore(goal_path.parent).get(goal_path.stem)
    except RecordingError:  # not a studio goal's file name: a plain image, no sidecar
        goal = None
    if goal is None:
        return RunGoal(image, {"name": goal_path.stem, "source": "file", "task": None, "rig": None, "time": None},
                       None)
    if goal.task is not None and rig.task is not None and goal.task != rig.task:
        raise ConfigError(f"goal {goal.name!r} was made on {goal.rig or 'another rig'} (the {goal.task} task); "
                          f"this rig is {rig.spec} (the {rig.task} task): choose a {rig.task} goal in the Goals tab")
    info = {"name": goal.name, "source": goal.source, "task": goal.task, "rig": goal.rig, "time": goal.time}
    return RunGoal(image, info, goal.truth)


def start_face_warning(rig, goal: RunGoal) -> str | None:
    """A warning when ``goal`` is a die goal on the face a reset of ``rig`` puts on top (the run
    starts on it: its success would say nothing), else None. Read before the run from the simulated
    die's reset face; a rig that does not say its start face gives None (the run's record still
    marks it: :func:`~tactile_studio.control.records.start_metrics`)."""
    face = (goal.truth or {}).get("die_top_face")
    task = getattr(getattr(rig, "world", None), "task", None)  # the simulated task, read only
    start = getattr(task, "start_face", None)
    if face is None or not isinstance(start, int) or face != start:
        return None
    return (f"goal {goal.info.get('name')!r} shows face {face} on top, the face the die starts on: the run begins "
            "at its goal, so its success says nothing; capture a goal on another face")


def _outcome_text(metrics: dict, goal_truth: dict | None) -> str:
    """``, L2 0.12 mm, die face 7 (goal 7): success`` -- the task units of a finished run."""
    text = ""
    if metrics.get("l2_mm") is not None:
        text += f", L2 {metrics['l2_mm']:.2f} mm"
    else:
        text += ", no L2 in mm (the goal has no ground truth)" if not goal_truth else ", no L2 in mm (no contact)"
    if metrics.get("success") is not None:
        face = (metrics.get("final_truth") or {}).get("die_top_face")
        text += f", die face {face} (goal {goal_truth['die_top_face']}): {'success' if metrics['success'] else 'missed'}"
    if metrics.get("deflection_err_deg") is not None:
        text += f", stick deflection off by {metrics['deflection_err_deg']:.1f} deg"
    start = metrics.get("start") or {}
    if start.get("l2_mm") is not None:
        text += f", started {start['l2_mm']:.2f} mm away"
    if start.get("goal_on_start_face"):
        text += "; the goal is the die's start face (on top before the first action): choose a goal on another face"
    edge = edge_note(metrics.get("edge_held"))
    if edge:
        text += f"; {edge}"
    return text


def run_toward_goal(rig, controller, goal: RunGoal, *, steps: int, run_dir: Path, seed: int, label: str,
                     progress: Callable[[dict], None], cancel: threading.Event, cost_title: str) -> dict:
    """The body shared by the MPC and centroid jobs: run, report every step, write the run.

    The goal's ground truth (captured on the simulator) goes to :func:`run_episode`, so the run
    is scored in mm (and die success) by the benchmark's own :func:`final_metrics`.
    """
    from tactile_studio.control.episode import RunCancelled, RunConfig, run_episode
    from tactile_studio.control.records import write_run
    from tactile_studio.rig import MODEL_SIZE, to_model_image
    from tactile_studio.studio.live import difference_view
    from tactile_studio.studio.strips import PANEL_SCALE, frames_grid, hstack, thinned, tile, titled, vstack
    from tactile_studio.studio.workspace import goal_digest

    goal_small = to_model_image(goal.image, MODEL_SIZE)
    actual: list[np.ndarray] = []  # model-size real frames, one per step (the frame each step saw)
    cost_x: list[int] = []
    cost_y: list[float] = []
    t0 = time.perf_counter()
    scale = PANEL_SCALE

    def strip(current, predicted, now: str = "now") -> np.ndarray:
        # rows of three: goal | now | difference; the plan thinned to three (t+5, t+10, t+15 of 15); the last real frames
        small = to_model_image(current, MODEL_SIZE)
        head = hstack([tile(goal_small, scale=scale, label="goal"), tile(small, scale=scale, label=now),
                       tile(difference_view(small, goal_small), scale=scale, label="|now - goal| x4")], gap_px=8)
        rows = [head]
        if predicted is not None and len(predicted):
            shown, ahead = thinned(list(predicted), LIVE_COLS)
            rows += titled("the best plan's predicted frames", hstack(
                [tile(p, scale=scale, label=f"plan t+{k}") for k, p in zip(ahead, shown, strict=True)], gap_px=8),
                width=head.shape[1])
        if actual:
            recent = actual[-LIVE_ACTUAL_FRAMES:]
            rows += titled("the last real frames", frames_grid(
                recent, scale=scale, cols=LIVE_COLS, gap_px=8, first_index=len(actual) - len(recent)),
                width=head.shape[1])
        return vstack(rows, gap_px=8)

    def on_step(step: int, answer, frame) -> None:
        actual.append(to_model_image(frame, MODEL_SIZE))
        if answer.cost is not None and np.isfinite(answer.cost):
            cost_x.append(step)
            cost_y.append(float(answer.cost))
        done = step + 1
        per_step = (time.perf_counter() - t0) / done
        cost = "" if answer.cost is None else f", cost {answer.cost:.5f}"
        a = np.asarray(answer.action_mm, dtype=float)
        info = {"fraction": done / steps, "eta_s": per_step * (steps - done),
                "text": f"step {done}/{steps}: action ({a[0]:+.2f}, {a[1]:+.2f}, {a[2]:+.2f}) mm{cost}",
                "strip": strip(frame, answer.predicted)}
        if len(cost_x) >= 2:
            info["plot"] = {"title": cost_title, "x": list(cost_x), "y": list(cost_y)}
        progress(info)

    warning = start_face_warning(rig, goal)
    if warning:
        log.warning("%s", warning)
    progress({"fraction": 0.0, "eta_s": None,
              "text": f"{label}: pressing into the object" + (f" (warning: {warning})" if warning else "")})
    try:  # Cancel and STOP end the run before its next move (the runner checks before each one)
        record = run_episode(rig, controller, goal.image, config=RunConfig(steps=steps),
                             rng=np.random.default_rng([seed, 1]), goal_truth=goal.truth, progress=on_step,
                             cancel=cancel)
    except RunCancelled:
        return {"run": None, "cancelled": True}
    record.info.update({"seed": seed, "studio": True, "cancelled": bool(record.info.get("cancelled")
                                                                        or record.info.get("stopped")
                                                                        or cancel.is_set()),
                        "goal": goal.info, "goal_digest": goal_digest(record.goal_model)})
    if record.metrics.get("l2_mm") is None and goal.truth is None and goal.info.get("source") == "upload":
        record.metrics["l2_missing"] = (f"goal {goal.info['name']!r} was uploaded: an uploaded image has no ground "
                                        "truth, so this run reports the image MSE, not mm")
    run_dir = write_run(_free_run_dir(run_dir), record)
    final = record.arrays["frames"][-1]
    actual.append(final)
    mse = record.metrics.get("mse")
    text = (f"{record.steps} steps, final image MSE {mse:.5f}{_outcome_text(record.metrics, goal.truth)}; "
            f"wrote runs/{run_dir.name}")
    info = {"fraction": record.steps / steps, "eta_s": 0.0, "text": text,
            "strip": strip(final, None, "final")}
    if len(cost_x) >= 2:
        info["plot"] = {"title": cost_title, "x": list(cost_x), "y": list(cost_y)}
    progress(info)
    if record.info.get("failed"):  # written first, then reported as the job's failure
        raise RecordingError(f"the run failed after {record.steps} steps ({record.info['failed']}); "
                             f"the sensor was lifted where the stage could move, and the steps so far are "
                             f"in runs/{run_dir.name}")
    return {"run": str(run_dir), "steps": record.steps, "mse": mse, "l2_mm": record.metrics.get("l2_mm"),
            "success": record.metrics.get("success"), "goal": goal.info["name"], "cancelled": record.info["cancelled"]}


def _load_goal(rig, goal_path: Path) -> np.ndarray:
    from tactile_studio.control.records import goal_from_file

    goal, warning = goal_from_file(Path(goal_path), tuple(rig.sensor.native_size))
    if warning:
        log.warning("%s", warning)
    return goal
