"""Review: datasets under ``datasets/*/`` (browse an episode as a strip of its 48x64 frames)
and runs under ``runs/*/`` (their metrics, and the strip images they saved).

The run format is written by the controllers (issue 6); until it exists, a run folder is
shown as its ``metrics.json`` (if any) and the first PNG it holds.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from tactile_studio.data.episodes import EpisodeStore, episode_indices, read_meta
from tactile_studio.errors import RecordingError
from tactile_studio.studio.state import StudioState
from tactile_studio.studio.strips import frames_grid, tile

NOTHING = "(nothing recorded yet)"
STRIP_COLS = 4  # 48x64 tiles at 2x: four across fill the panel


@dataclass(frozen=True)
class Entry:
    label: str  # what the dropdown shows: "dataset: ball-1" / "run: mpc-2"
    kind: str  # dataset | run
    path: Path


def list_entries(datasets_dir: Path, runs_dir: Path) -> list[Entry]:
    """Datasets (folders with a meta.json) and run folders, newest first within each kind."""
    out = []
    for kind, folder in (("dataset", datasets_dir), ("run", runs_dir)):
        if not folder.is_dir():
            continue
        dirs = [p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")]
        if kind == "dataset":
            dirs = [p for p in dirs if (p / "meta.json").is_file()]
        for p in sorted(dirs, key=lambda p: p.stat().st_mtime, reverse=True):
            out.append(Entry(f"{kind}: {p.name}", kind, p))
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


def run_view(root: Path) -> tuple[np.ndarray, str]:
    """(image, markdown) for a run folder: its metrics and its first saved PNG."""
    lines = [f"**{root.name}**"]
    metrics = root / "metrics.json"
    if metrics.is_file():
        try:
            data = json.loads(metrics.read_text())
            lines += [f"- {k}: {v}" for k, v in data.items()] if isinstance(data, dict) else [f"- {data}"]
        except (OSError, ValueError) as exc:
            lines.append(f"- metrics.json unreadable: {exc}")
    files = sorted(p.name for p in root.iterdir())
    lines.append(f"<small>{len(files)} files: {', '.join(files[:12])}{' ...' if len(files) > 12 else ''}</small>")
    pngs = sorted(root.glob("*.png"))
    image = None
    if pngs:
        bgr = cv2.imread(str(pngs[0]), cv2.IMREAD_COLOR)
        image = None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return (image if image is not None else tile(None, label="no images in this run")), "\n".join(lines)


class ReviewPanel:
    """The Review tab; refreshes itself when a collection job ends."""

    def __init__(self, gui, state: StudioState):
        self.state = state
        self._entries: list[Entry] = []
        self.source = gui.add_dropdown("Recording", [NOTHING])
        self.source.on_update(lambda _: self._show())
        refresh = gui.add_button("Refresh", icon="refresh")
        refresh.on_click(lambda _: self.refresh())
        self.episode = gui.add_slider("Episode", min=0, max=1, step=1, initial_value=0, disabled=True)
        self.episode.on_update(lambda _: self._show())
        self.info = gui.add_markdown("")
        self.image = gui.add_image(tile(None, label="nothing selected"), format="png")
        state.on("datasets", lambda _: self.refresh())
        self.refresh()

    def refresh(self) -> None:
        self._entries = list_entries(self.state.datasets_dir, self.state.runs_dir)
        labels = [e.label for e in self._entries] or [NOTHING]
        current = self.source.value
        self.source.options = labels
        self.source.value = current if current in labels else labels[0]
        self._show()

    def _entry(self) -> Entry | None:
        return next((e for e in self._entries if e.label == self.source.value), None)

    def _show(self) -> None:
        entry = self._entry()
        try:
            if entry is None:
                self.info.content = "Collect a dataset in the Jobs tab, or run MPC, to see it here."
                self.episode.disabled = True
                return
            if entry.kind == "run":
                self.episode.disabled = True
                self.image.image, self.info.content = run_view(entry.path)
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
            strip, caption = episode_strip(entry.path, index)
            self.image.image = strip
            self.info.content = dataset_summary(entry.path) + f"\n\n{caption}"
        except (RecordingError, OSError) as exc:
            self.info.content = f"cannot show {entry.label if entry else '?'}: {exc}"
