"""Runs in task units, and runs toward the same goal side by side (the Review tab's run views).

A :class:`RunRow` is what a list needs of a run: its controller, its goal's name and
fingerprint, where it started and ended (L2 in mm, image MSE), die success, the actions the
travel box held and its seed, read from ``run.json`` (and the
48x64 ``goal_model.png`` for runs that did not record their goal's fingerprint: the CLI's
and the benchmark's). Runs are grouped by the fingerprint (:func:`group_runs`), so two runs
toward the same goal image are compared whatever the goal is called now. The table says where
a comparison is unfair (:func:`fairness_notes`): runs that started at different distances, a
die goal that was the start face, actions held at the travel edge. A run recorded before the
start and the edge were recorded shows them blank.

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
from tactile_studio.control.records import EDGE_HELD_MM, centroid_l2_mm, image_mse, run_ending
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
    # Where the run started (records.start_metrics) and how often the travel box held it
    # (records.edge_held): None in runs recorded before they were (shown blank).
    start_l2_mm: float | None = None
    start_mse: float | None = None
    goal_on_start_face: bool | None = None  # die: the goal's face was on top at the start
    edge_held: dict | None = None
    seed: int | None = None  # the studio's run seed: the same seed, the same reset on a simulated rig

    @property
    def goal_label(self) -> str:
        return self.goal_name or f"goal {self.goal_digest[:6]}"

    def result(self) -> str:
        """``0.12 mm`` / ``MSE 0.00031`` (+ die success), the run's outcome in the fewest words."""
        text = f"{self.l2_mm:.2f} mm" if self.l2_mm is not None else (
            f"MSE {self.mse:.5f}" if self.mse is not None else "no metrics")
        if self.success is not None:
            text += (", success" if self.success else ", missed") + (" (goal = start face)" * bool(self.goal_on_start_face))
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
    start = metrics.get("start") if isinstance(metrics.get("start"), dict) else {}
    seed = info.get("seed")
    row = RunRow(path=run_dir, name=name, controller=str(meta.get("controller", "?")),
                 task=meta.get("task") if isinstance(meta.get("task"), str) else None,
                 goal_name=goal.get("name") if isinstance(goal.get("name"), str) else None,
                 goal_digest=digest, l2_mm=_num(metrics.get("l2_mm")), mse=_num(metrics.get("mse")),
                 success=metrics.get("success") if isinstance(metrics.get("success"), bool) else None,
                 l2_missing=metrics.get("l2_missing") if isinstance(metrics.get("l2_missing"), str) else None,
                 steps=int(steps) if isinstance(steps, int) else 0, ended=run_ending(info),
                 mtime=workspace.mtime(meta_path), start_l2_mm=_num(start.get("l2_mm")),
                 start_mse=_num(start.get("mse")),
                 goal_on_start_face=start.get("goal_on_start_face") if isinstance(start.get("goal_on_start_face"),
                                                                                  bool) else None,
                 edge_held=metrics.get("edge_held") if isinstance(metrics.get("edge_held"), dict) else None,
                 seed=seed if isinstance(seed, int) and not isinstance(seed, bool) else None)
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


def _edge_cell(held: dict | None) -> str:
    """``13/20 (y)``: the actions the travel box held back; ``0/20``; ``-`` when not recorded."""
    if not isinstance(held, dict) or not isinstance(held.get("steps"), int):
        return "-"
    axes = "".join(a for a in "xyz" if isinstance(held.get(a), int) and held[a] > 0)
    return f"{held['steps']}/{held.get('of', '?')}" + (f" ({axes})" if axes else "") + (" ⚠" if held["steps"] else "")


def compare_table(rows: list[RunRow]) -> str:
    """The markdown table of a goal's runs, oldest first, numbered as in the images: where each
    started and ended (L2 in mm where the truth is known; the image MSE always), die success
    (marked where the goal was the start face), the actions held at the travel edge and the steps;
    under it, the runs by seed (on a simulated rig, the same seed is the same start) and
    :func:`fairness_notes`. Fields a run recorded before they existed are blank (``-``)."""
    die = any(r.success is not None for r in rows)
    head = ("| # | run | controller | L2 [mm] start → final | MSE start → final |"
            + (" die |" if die else "") + " edge held | steps |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for i, r in enumerate(rows, 1):
        cells = [str(i), r.name, r.controller + (f" ({r.ended})" if r.ended else ""),
                 f"{_cell(r.start_l2_mm, '.3f')} → {_cell(r.l2_mm, '.3f')}",
                 f"{_cell(r.start_mse, '.5f')} → {_cell(r.mse, '.5f')}"]
        if die:
            cells.append("-" if r.success is None else ("success" if r.success else "missed")
                         + (" (goal = start face)" if r.goal_on_start_face else ""))
        cells += [_edge_cell(r.edge_held), str(r.steps)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += seeds_note(rows)
    lines += fairness_notes(rows)
    missing = next((r.l2_missing for r in rows if r.l2_mm is None and r.l2_missing), None)
    if missing:
        lines.append(f"\nno L2 in mm: {missing}")
    return "\n".join(lines)


def _numbers(indices: list[int]) -> str:
    return f"run{'s' * (len(indices) > 1)} {', '.join(map(str, indices))}"


def seeds_note(rows: list[RunRow]) -> list[str]:
    """``starts: runs 1, 3 from seed 11; run 2 from seed 12``: which runs share a start (a seed;
    the same reset on a simulated rig); runs that recorded none are left out (seeds are long:
    a line, not a column that would widen the table past the panel)."""
    by_seed: dict[int, list[int]] = {}
    for i, r in enumerate(rows, 1):
        if r.seed is not None:
            by_seed.setdefault(r.seed, []).append(i)
    if not by_seed:
        return []
    return ["\nstarts: " + "; ".join(f"{_numbers(runs)} from seed {seed}" for seed, runs in by_seed.items())]


START_SPREAD_MM = 0.5  # starts further apart than this are called out: the runs did not face the same task


def fairness_notes(rows: list[RunRow]) -> list[str]:
    """The lines under the table that say where a comparison is unfair: different starts, a die
    goal that was the start face, actions held at the travel edge."""
    notes = []
    starts = [(i, r.start_l2_mm) for i, r in enumerate(rows, 1) if r.start_l2_mm is not None]
    if len(starts) >= 2:
        lo, hi = min(starts, key=lambda s: s[1]), max(starts, key=lambda s: s[1])
        if hi[1] - lo[1] > START_SPREAD_MM:
            notes.append(f"\n**different starts**: run {lo[0]} started {lo[1]:.2f} mm from the goal, run {hi[0]} "
                         f"{hi[1]:.2f} mm; runs with the same seed start alike on a simulated rig")
    if len(starts) < len(rows):
        notes.append("\nstart not recorded (blank): runs made before the start was recorded")
    faced = [str(i) for i, r in enumerate(rows, 1) if r.goal_on_start_face]
    if faced:
        notes.append(f"\n**goal = the die's start face** (run {', '.join(faced)}): the goal face was on top before "
                     "the first action, so a success there says nothing of the controller")
    edged = [str(i) for i, r in enumerate(rows, 1) if isinstance(r.edge_held, dict) and r.edge_held.get("steps")]
    if edged:
        notes.append(f"\n**held at the travel edge** (run {', '.join(edged)}): actions whose target the travel box "
                     f"cut by more than {EDGE_HELD_MM:g} mm; the stage pushed against its limit")
    return notes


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


NEW_START = "a new start (a fresh seed)"


def start_choices(rows: list[RunRow]) -> dict[str, int | None]:
    """What Compare's "Start" dropdown offers to run the chosen controllers from: each seed the
    goal's runs started from (its first run named, with its start distance), then a fresh seed (None)."""
    out: dict[str, int | None] = {}
    seen: set[int] = set()
    for i, r in enumerate(rows, 1):
        if r.seed is None or r.seed in seen:
            continue
        seen.add(r.seed)
        where = f", {r.start_l2_mm:.2f} mm away" if r.start_l2_mm is not None else ""
        out[f"run {i}'s start ({r.controller}, seed {r.seed}{where})"] = r.seed
    out[NEW_START] = None
    return out


def run_goal_of(record, fallback_name: str):
    """The goal of a recorded run as a new run takes it (:class:`~tactile_studio.studio.goal_runs.RunGoal`):
    the very image, what the studio knew of it and its truth, so the new run compares with this one."""
    from tactile_studio.studio.goal_runs import RunGoal

    info = record.info.get("goal") if isinstance(record.info.get("goal"), dict) else {}
    info = {"name": fallback_name, "source": "run", "rig": record.rig, "time": None, **info,
            "task": info.get("task") or record.task}
    return RunGoal(np.asarray(record.goal), info, record.goal_truth)
