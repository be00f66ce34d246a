"""Runs in task units, and runs toward the same goal side by side (the Review tab's run views).

A :class:`RunRow` is what a list needs of a run: its controller, its goal's name and
fingerprint, its final L2 in mm, image MSE and die success, read from ``run.json`` (and the
48x64 ``goal_model.png`` for runs that did not record their goal's fingerprint: the CLI's
and the benchmark's). Runs are grouped by the fingerprint (:func:`group_runs`), so two runs
toward the same goal image are compared whatever the goal is called now.

Every number here comes from the run's own record: the final metrics were computed by
:func:`tactile_studio.control.episode.final_metrics` when the run ended, and the per-step
curves use the same :func:`~tactile_studio.control.episode.centroid_l2_mm` (and
:func:`~tactile_studio.control.episode.image_mse`) on the recorded truths and frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tactile_studio import imageio
from tactile_studio.control.records import centroid_l2_mm, image_mse, run_ending
from tactile_studio.studio import workspace
from tactile_studio.studio.curves import Series, plot_curves
from tactile_studio.studio.strips import PANEL_COLS, PANEL_SCALE, grid, tile, vstack

MAX_COMPARED = 8  # runs in one comparison (the newest); the table lists them all


def _num(value) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) \
        else None


@dataclass(frozen=True)
class RunRow:
    """One run as the lists and the comparison show it."""

    path: Path
    name: str  # the run directory relative to runs/
    controller: str
    task: str | None
    goal_name: str | None  # what the studio called the goal when the run was made
    goal_digest: str  # the goal image's fingerprint (workspace.goal_digest)
    l2_mm: float | None
    mse: float | None
    success: bool | None  # die: the goal face on top
    l2_missing: str | None  # why there is no l2_mm
    steps: int
    ended: str | None  # cancelled | stopped | failed (records.run_ending); None: all its steps
    mtime: float

    @property
    def goal_label(self) -> str:
        return self.goal_name or f"goal {self.goal_digest[:6]}"

    def result(self) -> str:
        """``0.12 mm`` / ``MSE 0.00031`` (+ die success), the run's outcome in the fewest words."""
        text = f"{self.l2_mm:.2f} mm" if self.l2_mm is not None else (
            f"MSE {self.mse:.5f}" if self.mse is not None else "no metrics")
        if self.success is not None:
            text += ", success" if self.success else ", missed"
        return text + (f", {self.ended}" if self.ended else "")


_ROWS: dict[tuple[str, int], RunRow] = {}  # (run.json path, mtime_ns) -> row: a refresh rereads only new runs


def run_row(run_dir: Path, runs_dir: Path) -> RunRow:
    """Read one run's row (RecordingError if its run.json or goal image is unreadable)."""
    run_dir = Path(run_dir)
    meta_path = run_dir / "run.json"
    key = (str(meta_path), meta_path.stat().st_mtime_ns)
    if key in _ROWS:
        return _ROWS[key]
    meta = workspace.read_json_object(meta_path)
    info = meta.get("info") if isinstance(meta.get("info"), dict) else {}
    metrics = meta.get("metrics") if isinstance(meta.get("metrics"), dict) else {}
    goal = info.get("goal") if isinstance(info.get("goal"), dict) else {}
    digest = info.get("goal_digest")
    if not isinstance(digest, str) or not digest:
        digest = workspace.goal_digest(imageio.read_image(run_dir / "goal_model.png"))
    try:
        name = run_dir.relative_to(runs_dir).as_posix()
    except ValueError:
        name = run_dir.name
    steps = meta.get("steps")
    row = RunRow(path=run_dir, name=name, controller=str(meta.get("controller", "?")),
                 task=meta.get("task") if isinstance(meta.get("task"), str) else None,
                 goal_name=goal.get("name") if isinstance(goal.get("name"), str) else None,
                 goal_digest=digest, l2_mm=_num(metrics.get("l2_mm")), mse=_num(metrics.get("mse")),
                 success=metrics.get("success") if isinstance(metrics.get("success"), bool) else None,
                 l2_missing=metrics.get("l2_missing") if isinstance(metrics.get("l2_missing"), str) else None,
                 steps=int(steps) if isinstance(steps, int) else 0, ended=run_ending(info),
                 mtime=workspace.mtime(meta_path))
    _ROWS[key] = row
    return row


def group_runs(rows: list[RunRow]) -> dict[str, list[RunRow]]:
    """Runs by their goal's fingerprint, oldest first within a goal; goals with the newest run first."""
    groups: dict[str, list[RunRow]] = {}
    for row in sorted(rows, key=lambda r: r.mtime):
        groups.setdefault(row.goal_digest, []).append(row)
    return dict(sorted(groups.items(), key=lambda kv: kv[1][-1].mtime, reverse=True))


def group_label(rows: list[RunRow]) -> str:
    """What the comparison's goal dropdown shows: the goal's latest name and how the runs went."""
    controllers = sorted({r.controller for r in rows})
    return f"{rows[-1].goal_label} ({len(rows)} run{'s' * (len(rows) != 1)}: {', '.join(controllers)})"


def distance_curve(record) -> tuple[str, list[float | None]]:
    """(y label, per-frame distance to the goal) of a run: L2 in mm where the goal's truth is
    known (the simulator's centroids, the metric's own formula), else the image MSE."""
    truth = record.goal_truth
    centroids = record.arrays.get("truth_centroid_mm")
    if truth and truth.get("centroid_mm") is not None and centroids is not None:
        values = [centroid_l2_mm(truth, {"centroid_mm": None if np.isnan(c).any() else c.tolist()})
                  for c in centroids]
        return "L2 to the goal [mm]", values
    return "image MSE to the goal", [image_mse(record.goal_model, f) for f in record.arrays["frames"]]


def _cell(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def compare_table(rows: list[RunRow]) -> str:
    """The markdown table of a goal's runs, oldest first, numbered as in the images."""
    die = any(r.success is not None for r in rows)
    head = "| # | run | controller | final L2 [mm] | image MSE |" + (" die |" if die else "") + " steps |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for i, r in enumerate(rows, 1):
        cells = [str(i), r.name, r.controller + (f" ({r.ended})" if r.ended else ""),
                 _cell(r.l2_mm, ".3f"), _cell(r.mse, ".5f")]
        if die:
            cells.append("-" if r.success is None else ("success" if r.success else "missed"))
        cells.append(str(r.steps))
        lines.append("| " + " | ".join(cells) + " |")
    missing = next((r.l2_missing for r in rows if r.l2_mm is None and r.l2_missing), None)
    if missing:
        lines.append(f"\nno L2 in mm: {missing}")
    return "\n".join(lines)


def compare_view(rows: list[RunRow], records: list) -> tuple[np.ndarray, np.ndarray, str]:
    """(goal and final frames side by side, distance-per-step plot, markdown table) of runs toward one goal.

    Args:
        rows: the goal's runs (:func:`group_runs`), oldest first.
        records: their :class:`~tactile_studio.control.records.RunRecord`, same order.
    """
    shown = list(zip(rows, records, strict=True))[-MAX_COMPARED:]
    first = len(rows) - len(shown) + 1
    tiles = [tile(shown[-1][1].goal_model, scale=PANEL_SCALE, label=f"goal: {rows[-1].goal_label}")]
    for i, (row, record) in enumerate(shown, first):
        tiles.append(tile(record.arrays["frames"][-1], scale=PANEL_SCALE, label=f"{i} {row.controller} {row.result()}"))
    finals = grid(tiles, cols=PANEL_COLS, gap_px=8)
    curves = [distance_curve(record) for _, record in shown]
    in_mm = all(label.endswith("[mm]") for label, _ in curves)
    if not in_mm:  # one run without truth: compare them all by the image MSE
        curves = [("image MSE to the goal", [image_mse(rec.goal_model, f) for f in rec.arrays["frames"]])
                  for _, rec in shown]
    ylabel = curves[0][0]
    series = [Series(f"{i} {row.controller}", np.arange(len(values), dtype=float),
                     np.array([np.nan if v is None else v for v in values], dtype=float), markers=True)
              for i, ((row, _), (_, values)) in enumerate(zip(shown, curves, strict=True), first)]
    plot = plot_curves(series, title=f"{ylabel} per step", y_from_zero=True).image
    text = f"**{rows[-1].goal_label}**: {len(rows)} run{'s' * (len(rows) != 1)} toward this goal\n\n" + compare_table(rows)
    if len(shown) < len(rows):
        text += f"\n\nthe images show the newest {len(shown)}"
    return vstack([finals], gap_px=0), plot, text
