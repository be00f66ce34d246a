"""The recordings the Review tab shows, listed and drawn: plain functions and pictures, no widgets.

:func:`list_entries` finds the datasets, runs and models of a workspace (defensively, through
:mod:`tactile_studio.studio.workspace`); :func:`dataset_summary` and :func:`episode_strip`
show a dataset's episode, :func:`run_view` and :func:`run_plots` a run (its goal, final
frame, metrics and plans against what followed), :func:`model_view` a model's validation
strip and numbers. The panel that puts them on the page is
:class:`~tactile_studio.studio.review.ReviewPanel`, in :mod:`~tactile_studio.studio.review`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tactile_studio import imageio
from tactile_studio.control.records import EDGE_HELD_MM, edge_note, run_ending
from tactile_studio.data.episodes import EpisodeStore, episode_indices, read_meta
from tactile_studio.errors import RecordingError
from tactile_studio.studio import workspace
from tactile_studio.studio.compare import RunRow, distance_curve, run_row
from tactile_studio.studio.strips import (
    PANEL_COLS,
    PANEL_SCALE,
    compare_rows,
    frames_grid,
    hstack,
    thinned,
    tile,
    titled,
    vstack,
)
from tactile_studio.studio.workspace import Skipped
from tactile_studio.wording import for_studio

log = logging.getLogger(__name__)

STRIP_COLS = PANEL_COLS  # an episode's frames: three across, ~120 px each in the panel
COMPARE_COLS = PANEL_COLS  # predicted/real pairs per row in a run's step view
PLAN_FRAMES = 6  # a plan's frames shown at a step: every k-th, so that at most this many remain


@dataclass(frozen=True)
class Entry:
    label: str  # the item: "dataset: ball-1" / "run: mpc-2" / "model: ball-1"
    kind: str  # dataset | run | model
    path: Path
    detail: str = ""  # what the dropdown adds: a run's controller, goal and result; a model's task

    @property
    def option(self) -> str:
        """The dropdown's text: the label, then the detail."""
        return f"{self.label} · {self.detail}" if self.detail else self.label


def list_entries(datasets_dir: Path, runs_dir: Path, models_dir: Path | None = None, *,
                 skipped: list[Skipped] | None = None) -> list[Entry]:
    """Datasets (folders with a valid meta.json), complete runs (``run.json``, any depth under
    ``runs_dir``) and models (folders with a ``model.pt``), newest first within each kind.

    A dataset or run with a bad file is left out; it and a model's bad ``eval.json`` are
    appended to ``skipped`` (when given).
    """
    datasets, bad = workspace.scan_datasets(Path(datasets_dir))
    runs, bad_runs = workspace.scan_runs(Path(runs_dir))
    models, bad_models = workspace.scan_models(Path(models_dir)) if models_dir is not None else ([], [])
    if skipped is not None:
        skipped += [*bad, *bad_runs, *bad_models]
    out = [Entry(f"dataset: {p.name}", "dataset", p) for p in datasets]
    for p in runs:
        try:
            row = run_row(p, Path(runs_dir))
            detail = f"{row.controller} → {row.goal_label}, {row.result()}"
        except (RecordingError, OSError) as exc:  # listed anyway: opening it says why in place
            detail = f"unreadable ({exc})"
        out.append(Entry(f"run: {p.relative_to(runs_dir).as_posix()}", "run", p, detail))
    out += [Entry(f"model: {p.name}", "model", p, f"task {workspace.model_task(p) or 'unknown'}") for p in models]
    return out


def run_rows(runs_dir: Path) -> list[RunRow]:
    """Every readable run's row (a bad one is left out here; the recordings list names it)."""
    rows = []
    for p in workspace.scan_runs(Path(runs_dir))[0]:
        try:
            rows.append(run_row(p, Path(runs_dir)))
        except (RecordingError, OSError) as exc:
            log.warning("run %s left out of the comparison: %s", p, exc)
    return rows


def dataset_summary(root: Path) -> str:
    meta = read_meta(root)
    n = len(episode_indices(root))
    return (f"**{root.name}**: {n} episodes of {meta.num_actions} actions, task {meta.task}, rig {meta.rig}, "
            f"action bounds {meta.action_bounds_mm} mm, repeat {meta.action_repeat}, seed {meta.seed}, "
            + ("z kept in a depth band below first contact (collected before lift-off)" if meta.z_window_mm is None
               else f"z from {meta.z_window_mm[0]:g} to +{meta.z_window_mm[1]:g} mm around first contact"))


def episode_strip(root: Path, index: int, *, scale: int = PANEL_SCALE, cols: int = STRIP_COLS) -> tuple[np.ndarray, str]:
    """(strip image, caption) of one episode's model-size frames."""
    store = EpisodeStore(root)
    episode = store.read(index)
    strip = frames_grid(episode.images, scale=scale, cols=cols, gap_px=2 * scale)
    caption = f"episode {index}: {episode.images.shape[0]} frames"
    force = episode.optional.get("force")
    if force is not None:
        caption += f", force {float(np.nanmin(force)):.2f}-{float(np.nanmax(force)):.2f} N"
    travel = np.abs(episode.actions).sum(axis=0)
    caption += f", travel x {travel[0]:.1f} y {travel[1]:.1f} z {travel[2]:.1f} mm"
    return strip, caption


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.5g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items() if x is not None)
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def planned_steps(record) -> list[int]:
    """The steps of a run that have a plan with predicted frames (MPC; step 0 sends a zero action)."""
    if "predictions" not in record.arrays:
        return []
    return [int(i) for i in np.flatnonzero(record.arrays["planned"])]


def step_caption(step: int, steps: int, planned: list[int]) -> str:
    """Which control step is on show, counted as the run counts them: a 20-step run has steps 0-19
    (step 0 acts before any plan, so its 19 plans are at steps 1-19), never "1 of 19"."""
    where = f"steps {planned[0]}-{planned[-1]}" if len(planned) > 1 else f"step {planned[0]}"
    return (f"step {step} of this {steps}-step run (steps 0-{steps - 1}; plans at {where}): its plan, "
            "predicted vs real frames below")


def _goal_line(record) -> str:
    goal = record.info.get("goal") if isinstance(record.info.get("goal"), dict) else {}
    name = goal.get("name") or "(not recorded: a run made outside the studio)"
    source = {"upload": "uploaded", "capture": "captured", "file": "an image file"}.get(goal.get("source"), "")
    truth = record.goal_truth
    known = "no ground truth" if not truth else "with the simulator's ground truth"
    return f"- goal: **{name}**" + (f" ({source}, {known})" if source else f" ({known})")


def run_summary(root: Path, record) -> str:
    """The markdown beside a run: what ran toward which goal, how it ended (in task units), its timings."""
    info, metrics = record.info, record.metrics
    ending = run_ending(info)
    lines = [f"**{root.name}**: {record.controller} on `{record.rig}`, {record.steps} steps"
             + (f" (**{ending}**)" if ending else ""), _goal_line(record)]
    if info.get("failed"):
        lines.append(f"- failed: {for_studio(str(info['failed']))}")
    start = metrics.get("start") if isinstance(metrics.get("start"), dict) else None
    if start is None:
        lines.append("- start: not recorded (a run made before the start was recorded)")
    elif start.get("l2_mm") is not None:
        lines.append(f"- start: **{start['l2_mm']:.3f} mm** from the goal (image MSE {_fmt(start.get('mse'))})")
    elif start.get("mse") is not None:
        lines.append(f"- start: image MSE {_fmt(start['mse'])} to the goal")
    if metrics.get("l2_mm") is not None:
        lines.append(f"- final L2 to the goal: **{metrics['l2_mm']:.3f} mm** (true pressure centroids)")
    elif metrics.get("l2_missing") or not record.goal_truth:
        lines.append(f"- no L2 in mm: {metrics.get('l2_missing') or 'the goal has no ground truth'}")
    if metrics.get("success") is not None:
        face = (metrics.get("final_truth") or {}).get("die_top_face")
        goal_face = (record.goal_truth or {}).get("die_top_face")
        lines.append(f"- die: face {face} on top, goal {goal_face}: **{'success' if metrics['success'] else 'missed'}**")
        if start is not None and start.get("goal_on_start_face"):
            lines.append(f"- **the goal is the die's start face**: face {goal_face} was on top before the first "
                         "action, so this success says nothing of the controller")
    edge = edge_note(metrics.get("edge_held"))
    if edge:
        lines.append(f"- **{edge}**: the travel box cut each target by more than {EDGE_HELD_MM:g} mm; "
                     "the stage pushed against its limit (and what it touched with it)")
    if metrics.get("mse") is not None:
        lines.append(f"- final image MSE: {_fmt(metrics['mse'])}")
    if metrics.get("deflection_err_deg") is not None:
        lines.append(f"- stick deflection error: {metrics['deflection_err_deg']:.2f} deg")
    costs = record.arrays.get("costs")
    if costs is not None and np.isfinite(costs).any():
        finite = costs[np.isfinite(costs)]
        lines.append(f"- cost: first {finite[0]:.5g}, last {finite[-1]:.5g}, min {finite.min():.5g}")
    for key, label in (("replan_s_median", "median replan s"), ("run_s", "run s"), ("model", "model"),
                       ("seed", "seed")):
        if info.get(key) is not None:
            lines.append(f"- {label}: {_fmt(info[key])}")
    return "\n".join(lines)


def run_goal_image(record, now_step: int | None = None) -> np.ndarray:
    """The run's goal, the frame at ``now_step`` (if given) and its final frame, side by side."""
    frames = record.arrays["frames"]
    goal = record.info.get("goal") if isinstance(record.info.get("goal"), dict) else {}
    final = f"final {record.metrics['l2_mm']:.2f} mm" if record.metrics.get("l2_mm") is not None \
        else f"final (step {len(frames) - 1})"
    tiles = [tile(record.goal_model, scale=PANEL_SCALE, label=f"goal: {goal.get('name') or 'goal'}")]
    if now_step is not None:
        tiles.append(tile(frames[now_step], scale=PANEL_SCALE, label=f"now: step {now_step}"))
    tiles.append(tile(frames[-1], scale=PANEL_SCALE, label=final))
    return hstack(tiles, gap_px=8)


def run_view(root: Path, step: int | None = None, record=None) -> tuple[np.ndarray, str]:
    """(image, markdown) for a run directory.

    The image: the goal beside the final frame on top; below, for MPC, the plan made at
    ``step`` (default: the first planned step), every k-th predicted frame over the real
    frame at the same step; for runs without plans, every frame of the run.
    """
    from tactile_studio.control.records import read_run

    record = read_run(root) if record is None else record
    frames = record.arrays["frames"]  # (N+1, 48, 64, 3)
    text = run_summary(root, record)
    planned = planned_steps(record)
    k = None
    if planned:
        k = planned[0] if step is None or step not in planned else step
    head = run_goal_image(record, k)
    if k is not None:
        # the plan's frames that the run lived to compare (every j-th, at most PLAN_FRAMES), over the real ones
        preds = list(record.arrays["predictions"][k][:len(frames) - 1 - k])  # (h, w, 3) each
        shown, ahead = thinned(preds, PLAN_FRAMES)
        rows = compare_rows(shown, [frames[k + a] for a in ahead], first_step=k, cols=COMPARE_COLS,
                            scale=PANEL_SCALE, gap_px=8, ahead=ahead)
        cost = record.arrays["costs"][k]
        parts = [head, *titled(f"step {k}'s plan" + (f", cost {cost:.5f}" if np.isfinite(cost) else "")
                               + ": predicted / real", rows, width=head.shape[1])]
        text += "\n\n" + step_caption(k, record.steps, planned)
    else:
        grid = frames_grid(frames, scale=PANEL_SCALE, cols=COMPARE_COLS, gap_px=8)
        parts = [head, *titled("every frame of the run", grid)]
    return vstack(parts, gap_px=8), text


def _eval_lines(report: Path) -> list[str]:
    """The numbers of a model's eval.json as markdown list items; a bad file gives one line saying why."""
    try:
        data = workspace.read_json_object(report)
        lines = [f"- {key}: {_fmt(data[key])}" for key in ("steps", "train_loss", "val_loss", "ratio_last_step",
                                                            "windows", "wall_s") if data.get(key) is not None]
        mse, copy = data.get("per_step_mse"), data.get("per_step_copy_last")
        if mse and copy:
            lines.append(f"- held-out MSE at step {len(mse)}: {float(mse[-1]):.5f} (copy-last {float(copy[-1]):.5f})")
        return lines
    except RecordingError as exc:
        return [f"- eval.json skipped: {exc}"]
    except (TypeError, ValueError, KeyError, IndexError) as exc:  # numbers of the wrong shape
        return [f"- eval.json skipped: unexpected contents ({exc.__class__.__name__}: {exc})"]


def model_view(root: Path) -> tuple[np.ndarray, str]:
    """(image, markdown) for a model directory: its validation strip and its eval.json numbers."""
    lines = [f"**{root.name}**"]
    report = root / "eval.json"
    if report.exists():
        lines += _eval_lines(report)
    else:
        lines.append("- no eval.json (written by `tactile-studio train`)")
    image = None
    strip = root / "strip.png"
    if strip.exists():
        try:
            image = imageio.read_image(strip)
        except RecordingError as exc:
            lines.append(f"- strip.png skipped: {exc}")
    if image is None:
        lines.append("- no validation strip (strip.png, written by `tactile-studio train`)")
        image = tile(None, label="no validation strip")
    else:
        lines.append("validation strip: held-out truth over the model's prediction")
    return image, "\n".join(lines)


def run_plots(record) -> tuple[np.ndarray, np.ndarray]:
    """(cost per step, distance to the goal per step) of a run, as pictures.

    The cost is the controller's own (MPC: the plan's cost; the baseline: its centroid
    distance in px); the distance is in mm where the goal's truth is known, else the image
    MSE. Pictures (:mod:`tactile_studio.studio.curves`), not uPlot: viser's uPlot keeps the
    y range of the first run shown when another run's data replaces it.
    """
    from tactile_studio.studio.curves import Series, plot_curves

    costs = np.asarray(record.arrays.get("costs", np.zeros(0)), dtype=float)
    steps = np.arange(costs.size, dtype=float)
    cost = plot_curves([Series(record.controller, steps, costs)], title=f"{record.controller}: cost per step",
                       y_from_zero=True, note=None if np.isfinite(costs).sum() >= 2 else "no cost recorded").image
    ylabel, values = distance_curve(record)
    dist = np.array([np.nan if d is None else d for d in values], dtype=float)
    distance = plot_curves([Series(record.controller, np.arange(dist.size, dtype=float), dist)],
                           title=f"{ylabel} per step", y_from_zero=True, note="step 0: the start").image
    return cost, distance
