"""Review: datasets under ``datasets/*/`` (browse an episode as a strip of its 48x64 frames),
runs under ``runs/`` and models under ``models/*/``.

A run (read with :func:`tactile_studio.control.episode.read_run`) shows its goal and final
frame side by side, its metrics, and, step by step, the frames the best plan predicted
against the real frames that followed (MPC), or all its frames (the centroid baseline).
A model shows the validation film strip and the numbers ``tactile-studio train`` leaves
beside it (``strip.png``, ``eval.json``).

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
from tactile_studio.studio.state import StudioState
from tactile_studio.studio.strips import caption, compare_rows, frames_grid, hstack, tile, vstack
from tactile_studio.studio.workspace import Skipped

log = logging.getLogger(__name__)

NOTHING = "(nothing recorded yet)"
STRIP_COLS = 4  # 48x64 tiles at 2x: four across fill the panel
COMPARE_COLS = 5  # predicted/real pairs per row in a run's step view


@dataclass(frozen=True)
class Entry:
    label: str  # what the dropdown shows: "dataset: ball-1" / "run: mpc-2" / "model: ball-1"
    kind: str  # dataset | run | model
    path: Path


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
    out += [Entry(f"run: {p.relative_to(runs_dir).as_posix()}", "run", p) for p in runs]
    out += [Entry(f"model: {p.name}", "model", p) for p in models]
    return out


def dataset_summary(root: Path) -> str:
    meta = read_meta(root)
    n = len(episode_indices(root))
    return (f"**{root.name}**: {n} episodes of {meta.num_actions} actions, task {meta.task}, rig {meta.rig}, "
            f"action bounds {meta.action_bounds_mm} mm, repeat {meta.action_repeat}, seed {meta.seed}")


def episode_strip(root: Path, index: int, *, scale: int = 2, cols: int = STRIP_COLS) -> tuple[np.ndarray, str]:
    """(strip image, caption) of one episode's model-size frames."""
    store = EpisodeStore(root)
    episode = store.read(index)
    strip = frames_grid(episode.images, scale=scale, cols=cols)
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


def run_summary(root: Path, record) -> str:
    """The markdown beside a run: what ran, how it ended, its metrics and timings."""
    info, metrics = record.info, record.metrics
    lines = [f"**{root.name}**: {record.controller} on `{record.rig}`, {record.steps} steps"
             + (" (**cancelled**)" if info.get("cancelled") else "")]
    for key in ("mse", "l2_mm", "success", "deflection_err_deg"):
        if metrics.get(key) is not None:
            lines.append(f"- {'final image MSE' if key == 'mse' else key}: {_fmt(metrics[key])}")
    costs = record.arrays.get("costs")
    if costs is not None and np.isfinite(costs).any():
        finite = costs[np.isfinite(costs)]
        lines.append(f"- cost: first {finite[0]:.5g}, last {finite[-1]:.5g}, min {finite.min():.5g}")
    for key, label in (("replan_s_median", "median replan s"), ("run_s", "run s"), ("model", "model"),
                       ("seed", "seed")):
        if info.get(key) is not None:
            lines.append(f"- {label}: {_fmt(info[key])}")
    return "\n".join(lines)


def run_view(root: Path, step: int | None = None, record=None) -> tuple[np.ndarray, str]:
    """(image, markdown) for a run directory.

    The image: goal | start | final on top; below, for MPC, the plan made at ``step``
    (default: the first planned step) as predicted frames over the real frames that
    followed; for runs without plans, every frame of the run.
    """
    from tactile_studio.control.episode import read_run

    record = read_run(root) if record is None else record
    frames = record.arrays["frames"]  # (N+1, 48, 64, 3)
    text = run_summary(root, record)
    planned = planned_steps(record)
    k = None
    if planned:
        k = planned[0] if step is None or step not in planned else step
    head = [tile(record.goal_model, scale=2, label="goal"), tile(frames[0], scale=2, label="start")]
    if k is not None:
        head.append(tile(frames[k], scale=2, label=f"now (step {k})"))
    head.append(tile(frames[-1], scale=2, label=f"final (step {len(frames) - 1})"))
    parts = [hstack(head, gap_px=6)]
    if k is not None:
        preds = record.arrays["predictions"][k]  # (H, h, w, 3)
        after = frames[k + 1:k + 1 + len(preds)]
        rows = compare_rows(preds, after, first_step=k, cols=COMPARE_COLS)
        cost = record.arrays["costs"][k]
        parts += [caption(f"step {k}: the plan's predicted frames over the real frames that followed"
                          + (f" (cost {cost:.5f})" if np.isfinite(cost) else ""), rows.shape[1]), rows]
        text += f"\n\nstep {k} of {len(planned)} planned steps: predicted vs real frames below"
    else:
        grid = frames_grid(frames, scale=2, cols=COMPARE_COLS)
        parts += [caption("every frame of the run", grid.shape[1]), grid]
    return vstack(parts), text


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


class ReviewPanel:
    """The Review tab; refreshes itself when a collection, training or run job ends."""

    def __init__(self, gui, state: StudioState):
        self.state = state
        self._entries: list[Entry] = []
        self._run_cache = None  # (path, record): the planned steps of the run on show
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
        labels = [e.label for e in self._entries] or [NOTHING]
        current = self.source.value
        self.source.options = labels
        self.source.value = current if current in labels else labels[0]
        self._show()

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
        return next((e for e in self._entries if e.label == self.source.value), None)

    def _show(self) -> None:
        entry = self._entry()
        opening = None if entry is None else entry.path  # the file to name if it fails
        try:
            self.step.disabled = True
            self.step.visible = entry is not None and entry.kind == "run"
            self.episode.visible = entry is None or entry.kind == "dataset"
            if entry is None:
                self.info.content = "Collect a dataset in the Jobs tab, or run MPC, to see it here."
                self.episode.disabled = True
                return
            if entry.kind == "model":
                self.episode.disabled = True
                self.image.image, self.info.content = model_view(entry.path)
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
        from tactile_studio.control.episode import read_run

        if self._run_cache is None or self._run_cache[0] != root:
            self._run_cache = (root, read_run(root))
        planned = planned_steps(self._run_cache[1])
        step = int(self.step.value)
        if planned:
            self.step.min, self.step.max = planned[0], max(planned[-1], planned[0] + 1)
            if step not in planned:
                step = min(planned, key=lambda k: abs(k - step))
            self.step.disabled = len(planned) < 2
        self.image.image, self.info.content = run_view(root, step, self._run_cache[1])
