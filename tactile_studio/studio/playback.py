"""Playing a recording back step by step: an episode of a dataset or a run, as a timeline.

A :class:`Timeline` is what a recording holds per step, whichever kind it is: the 48x64
frames, the stage positions, the actions, the normal force (where it was measured) and the
native frames (where they were recorded: ``save_native``). The Review tab's time slider
picks a step; :func:`frame_at` draws that step's frame (the native one at its own size when
recorded, else the 48x64 frame upscaled, and says which), :func:`plots_at` the force,
position and action plots with a marker at the step, :func:`step_text` the numbers at it.
Plain functions returning pictures and text; the panel is
:class:`~tactile_studio.studio.review.ReviewPanel`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tactile_studio.data.episodes import EpisodeStore
from tactile_studio.studio.curves import Series, plot_curves
from tactile_studio.studio.strips import PANEL_SCALE, labelled, tile, vstack

PLOT_SIZE = (300, 600)  # (H, W) px of each of the three plots
AXES = ("x", "y", "z")


@dataclass(frozen=True)
class Timeline:
    """One recording's per-step arrays; ``T`` actions, ``T + 1`` frames (step 0: before the first action)."""

    name: str  # "episode 3" / "run mpc-1"
    frames: np.ndarray  # (T+1, 48, 64, 3) uint8
    positions: np.ndarray  # (T+1, 3) mm
    actions: np.ndarray  # (T, 3) mm, action t sent at step t
    force: np.ndarray | None = None  # (T+1,) N; None: not recorded (NaN: unknown at that step)
    native: np.ndarray | None = None  # (T+1, H, W, 3) uint8; None: not recorded

    @property
    def last_step(self) -> int:
        return int(self.frames.shape[0]) - 1

    def clip(self, step: int) -> int:
        return min(max(int(step), 0), self.last_step)


def _force(values) -> np.ndarray | None:
    if values is None:
        return None
    force = np.asarray(values, dtype=float)
    return force if np.isfinite(force).any() else None  # all NaN: the rig measures no force


def episode_timeline(root: Path, index: int) -> Timeline:
    """Episode ``index`` of the dataset at ``root``."""
    episode = EpisodeStore(root).read(index)
    return Timeline(f"episode {index}", episode.images, np.asarray(episode.positions, float),
                    np.asarray(episode.actions, float), _force(episode.optional.get("force")),
                    episode.optional.get("native"))


def run_timeline(record, name: str) -> Timeline:
    """A run (:class:`~tactile_studio.control.records.RunRecord`) called ``name``."""
    arrays = record.arrays
    return Timeline(f"run {name}", arrays["frames"], np.asarray(arrays["positions_mm"], float),
                    np.asarray(arrays["actions_mm"], float), _force(arrays.get("force_n")), arrays.get("native"))


def native_note(timeline: Timeline) -> str:
    """Where "full size" (the image's expand button) comes from: the native frames, or the 48x64 ones."""
    if timeline.native is not None:
        h, w = timeline.native.shape[1:3]
        return f"full size: the native {w}x{h} frames recorded with this {timeline.name.split()[0]}"
    how = "`tactile-studio collect --native` keeps them" if timeline.name.startswith("episode") \
        else "the run kept none: RunConfig.save_native"
    return f"full size: the 48x64 frame upscaled (native frames were not recorded; {how})"


def frame_at(timeline: Timeline, step: int) -> np.ndarray:
    """The frame at ``step``, labelled: native size where recorded, else the 48x64 frame upscaled."""
    step = timeline.clip(step)
    if timeline.native is not None:
        frame = timeline.native[step]
        return labelled(frame, f"step {step}: native {frame.shape[1]}x{frame.shape[0]}")
    return tile(timeline.frames[step], scale=PANEL_SCALE, label=f"step {step}: 48x64 (no native frames)")


def step_text(timeline: Timeline, step: int) -> str:
    """The numbers at ``step``: position, force, and the action sent there."""
    step = timeline.clip(step)
    x, y, z = timeline.positions[step]
    parts = [f"**step {step}** of {timeline.name} (steps 0-{timeline.last_step})",
             f"position ({x:.2f}, {y:.2f}, {z:.2f}) mm"]
    if timeline.force is None:
        parts.append("force not recorded")
    elif np.isfinite(timeline.force[step]):
        parts.append(f"force {timeline.force[step]:.2f} N")
    else:
        parts.append("force unknown at this step")
    if step < timeline.actions.shape[0]:
        dx, dy, dz = timeline.actions[step]
        parts.append(f"action ({dx:+.2f}, {dy:+.2f}, {dz:+.2f}) mm")
    else:
        parts.append("no action (the last frame)")
    return ", ".join(parts)


def plots_at(timeline: Timeline, step: int) -> np.ndarray:
    """Force, position and action against the step, one above the other, each marked at ``step``."""
    step = timeline.clip(step)
    frames = np.arange(timeline.last_step + 1, dtype=float)
    if timeline.force is None:
        force = plot_curves([], title="force [N]", size=PLOT_SIZE, empty="force not recorded").image
    else:
        force = plot_curves([Series("force", frames, timeline.force)], title="force [N]", y_from_zero=True,
                            size=PLOT_SIZE, marker_x=step).image
    position = plot_curves([Series(a, frames, timeline.positions[:, i]) for i, a in enumerate(AXES)],
                           title="position [mm]", size=PLOT_SIZE, marker_x=step).image
    sent = np.arange(timeline.actions.shape[0], dtype=float)
    action = plot_curves([Series(f"d{a}", sent, timeline.actions[:, i]) for i, a in enumerate(AXES)],
                         title="action sent at the step [mm]", size=PLOT_SIZE, marker_x=step).image
    return vstack([force, position, action], gap_px=6)
