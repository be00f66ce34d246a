"""Review: datasets under ``datasets/*/`` (browse an episode as a strip of its 48x64 frames),
runs under ``runs/`` and models under ``models/*/``.

A run (read with :func:`tactile_studio.control.episode.read_run`) shows its goal (name and
image) beside its final frame, its metrics in task units (final L2 in mm from the
simulator's truth, die success; or why there is none), its cost per step and its distance
to the goal per step (uPlot), and, step by step, the frames the best plan predicted against
the real frames that followed (MPC), or all its frames (the centroid baseline).

Runs toward the same goal are compared side by side: the runs are grouped by their goal's
image (:func:`tactile_studio.studio.workspace.goal_digest`: the same goal file, whatever it is
called now and whichever front end made the run), and a goal's group shows a table
(controller, final L2 mm, image MSE, die success, steps), the final frames side by side
and the distance to the goal per step of every run in one plot.

A model shows the validation film strip and the numbers ``tactile-studio train`` leaves
beside it (``strip.png``, ``eval.json``), and the task it was trained on.

A file that cannot be read never stops the panel: the workspace is scanned defensively
(:mod:`tactile_studio.studio.workspace`), refused files are listed in a visible line under
the recordings, and an item that fails when opened says why in place of its view.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tactile_studio import imageio
from tactile_studio.data.episodes import EpisodeStore, episode_indices, episode_path, read_meta
from tactile_studio.errors import RecordingError
from tactile_studio.studio import workspace
from tactile_studio.studio.compare import RunRow, compare_view, distance_curve, group_label, group_runs, run_row
from tactile_studio.studio.state import StudioState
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

log = logging.getLogger(__name__)

NOTHING = "(nothing recorded yet)"
NO_GOALS = "(no runs yet)"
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
            f"action bounds {meta.action_bounds_mm} mm, repeat {meta.action_repeat}, seed {meta.seed}")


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
    lines = [f"**{root.name}**: {record.controller} on `{record.rig}`, {record.steps} steps"
             + (" (**cancelled**)" if info.get("cancelled") else ""), _goal_line(record)]
    if metrics.get("l2_mm") is not None:
        lines.append(f"- final L2 to the goal: **{metrics['l2_mm']:.3f} mm** (true pressure centroids)")
    elif metrics.get("l2_missing") or not record.goal_truth:
        lines.append(f"- no L2 in mm: {metrics.get('l2_missing') or 'the goal has no ground truth'}")
    if metrics.get("success") is not None:
        face = (metrics.get("final_truth") or {}).get("die_top_face")
        goal_face = (record.goal_truth or {}).get("die_top_face")
        lines.append(f"- die: face {face} on top, goal {goal_face}: **{'success' if metrics['success'] else 'missed'}**")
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
    from tactile_studio.control.episode import read_run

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
        text += f"\n\nstep {k} of {len(planned)} planned steps: predicted vs real frames below"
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


class ReviewPanel:
    """The Review tab; refreshes itself when a collection, training or run job ends."""

    def __init__(self, gui, state: StudioState):
        self.state = state
        self._entries: list[Entry] = []
        self._run_cache = None  # (path, record): the planned steps of the run on show
        self._records: dict[Path, tuple[float, object]] = {}  # run dir -> (mtime, record), for comparisons
        self._groups: dict[str, list[RunRow]] = {}  # goal fingerprint -> its runs
        self._group_options: dict[str, str] = {}  # the comparison dropdown's text -> fingerprint
        self.skipped: list[Skipped] = []  # found by the last scan, plus what failed when opened
        self._reported: set[Path] = set()  # skipped files already announced
        self.source = gui.add_dropdown("Recording", [NOTHING])
        self.source.on_update(lambda _: self._show())
        refresh = gui.add_button("Refresh", icon="refresh")
        refresh.on_click(lambda _: self.refresh())
        self.episode = gui.add_slider("Episode", min=0, max=1, step=1, initial_value=0, disabled=True)
        self.episode.on_update(lambda _: self._show())
        self.step = gui.add_slider("Step", min=0, max=1, step=1, initial_value=1, disabled=True,
                                   hint="a run's control step: its plan against what really followed")
        self.step.on_update(lambda _: self._show())
        self.info = gui.add_markdown("")
        self.image = gui.add_image(tile(None, label="nothing selected"), format="png")
        self.cost_plot = gui.add_image(tile(None, label="no run"), label="Cost per step", format="png",
                                       visible=False)
        self.distance_plot = gui.add_image(tile(None, label="no run"), label="This run's distance to the goal",
                                           format="png", visible=False)
        with gui.add_folder("Compare runs toward one goal"):
            self.compare_goal = gui.add_dropdown("Goal", [NO_GOALS],
                                                 hint="runs toward the same goal image, whatever made them")
            self.compare_goal.on_update(lambda _: self._show_comparison())
            self.compare_md = gui.add_markdown("Run MPC and the centroid baseline toward a goal to compare them here.")
            self.compare_image = gui.add_image(tile(None, label="no runs"), label="Goal and final frames",
                                               format="png", visible=False)
            self.compare_plot = gui.add_image(tile(None, label="no runs"), label="Distance to the goal per step",
                                              format="png", visible=False)
        self.skipped_md = gui.add_markdown("")
        for topic in ("datasets", "runs", "models"):
            state.on(topic, lambda _: self.refresh())
        self.refresh()

    def refresh(self) -> None:
        skipped: list[Skipped] = []
        self._entries = list_entries(self.state.datasets_dir, self.state.runs_dir, self.state.models_dir,
                                     skipped=skipped)
        self.skipped = skipped
        self._show_skipped()
        labels = [e.option for e in self._entries] or [NOTHING]
        current = self.source.value
        self.source.options = labels
        self.source.value = current if current in labels else labels[0]
        self._refresh_groups()
        self._show()

    def _refresh_groups(self) -> None:
        self._groups = group_runs(run_rows(self.state.runs_dir))
        self._group_options = {group_label(rows): digest for digest, rows in self._groups.items()}
        options = list(self._group_options) or [NO_GOALS]
        current = self.compare_goal.value
        self.compare_goal.options = options
        self.compare_goal.value = current if current in options else options[0]
        self._show_comparison()

    def select_comparison(self, digest: str) -> None:
        """Show the runs toward the goal with fingerprint ``digest`` (a run's own goal, when one is opened)."""
        option = next((o for o, d in self._group_options.items() if d == digest), None)
        if option is not None and option != self.compare_goal.value:
            self.compare_goal.value = option  # its on_update redraws

    def _record(self, path: Path):
        from tactile_studio.control.episode import read_run

        stamp = workspace.mtime(path / "run.json")
        cached = self._records.get(path)
        if cached is None or cached[0] != stamp:
            cached = (stamp, read_run(path))
            self._records[path] = cached
        return cached[1]

    def _show_comparison(self) -> None:
        rows = self._groups.get(self._group_options.get(self.compare_goal.value, ""), [])
        if not rows:
            self.compare_image.visible = self.compare_plot.visible = False
            self.compare_md.content = "Run MPC and the centroid baseline toward a goal to compare them here."
            return
        try:
            records = [self._record(r.path) for r in rows]
            image, plot, text = compare_view(rows, records)
        except Exception as exc:  # a run that passed the scan but fails to open: say so, keep the panel
            log.warning("cannot compare the runs toward %s: %s", rows[-1].goal_label, exc)
            self.compare_image.visible = self.compare_plot.visible = False
            self.compare_md.content = f"cannot compare the runs toward {rows[-1].goal_label}: {exc}"
            return
        self.compare_md.content = text
        self.compare_image.image, self.compare_plot.image = image, plot
        self.compare_image.visible = self.compare_plot.visible = True

    def _show_skipped(self) -> None:
        """The visible line of refused files; each newly refused file is announced once (log + browsers)."""
        root = self.state.workspace
        self.skipped_md.content = workspace.notice(self.skipped, root, what="files in the workspace")
        new = [s for s in self.skipped if s.path not in self._reported]
        if new:
            self._reported |= {s.path for s in new}
            self.state.notify("Skipped unreadable files", "; ".join(s.describe(root) for s in new), "warning")

    def _opened_badly(self, entry: Entry, path: Path, exc: Exception) -> None:
        """An item that passed the scan but failed when opened: say why in its place, and list it."""
        reason = workspace.reason_for(exc, path)
        self.info.content = f"cannot show {entry.label}: {reason}"
        self.image.image = tile(None, label="unreadable")
        if all(s.path != Path(path) for s in self.skipped):
            self.skipped.append(Skipped(Path(path), reason))
            self._show_skipped()

    def _entry(self) -> Entry | None:
        return next((e for e in self._entries if e.option == self.source.value), None)

    def _show(self) -> None:
        entry = self._entry()
        opening = None if entry is None else entry.path  # the file to name if it fails
        try:
            self.step.disabled = True
            self.step.visible = entry is not None and entry.kind == "run"
            self.cost_plot.visible = self.distance_plot.visible = False
            self.episode.visible = entry is None or entry.kind == "dataset"
            if entry is None:
                self.info.content = "Collect a dataset in the Jobs tab, or run MPC, to see it here."
                self.episode.disabled = True
                return
            if entry.kind == "model":
                self.episode.disabled = True
                self.image.image, self.info.content = model_view(entry.path)
                self.info.content += f"\n- trained on the task: {workspace.model_task(entry.path) or 'not recorded'}"
                return
            if entry.kind == "run":
                self.episode.disabled = True
                self._show_run(entry.path)
                return
            indices = episode_indices(entry.path)
            if not indices:
                self.episode.disabled = True
                self.info.content = dataset_summary(entry.path) + "\n\nno complete episodes yet"
                return
            self.episode.max = max(1, indices[-1])
            self.episode.disabled = len(indices) < 2
            index = int(self.episode.value)
            if index not in indices:
                index = min(indices, key=lambda i: abs(i - index))
            opening = episode_path(entry.path, index)
            strip, caption = episode_strip(entry.path, index)
            self.image.image = strip
            self.info.content = dataset_summary(entry.path) + f"\n\n{caption}"
        except Exception as exc:  # whatever a bad file provokes: shown in place, never a traceback
            if entry is None:
                raise
            log.warning("cannot show %s: %s", entry.label, exc)
            self._opened_badly(entry, opening, exc)

    def _show_run(self, root: Path) -> None:
        if self._run_cache is None or self._run_cache[0] != root:
            self._run_cache = (root, self._record(root))
            self._plot_run(self._run_cache[1])
            self.select_comparison(run_row(root, self.state.runs_dir).goal_digest)
        self.cost_plot.visible = self.distance_plot.visible = True
        planned = planned_steps(self._run_cache[1])
        step = int(self.step.value)
        if planned:
            self.step.min, self.step.max = planned[0], max(planned[-1], planned[0] + 1)
            if step not in planned:
                step = min(planned, key=lambda k: abs(k - step))
            self.step.disabled = len(planned) < 2
        self.image.image, self.info.content = run_view(root, step, self._run_cache[1])

    def _plot_run(self, record) -> None:
        self.cost_plot.image, self.distance_plot.image = run_plots(record)
