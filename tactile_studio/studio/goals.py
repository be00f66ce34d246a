"""Goals: goal tactile images on disk (:class:`GoalStore`) and the Goals panel.

A goal named ``NAME`` is three files in ``recordings/goals/``::

    NAME.png          the native frame (RGB, e.g. 240x320)
    NAME_48x64.png    the model image (area-downsampled, what the predictor compares)
    NAME.json         {"name", "position_mm": [x, y, z] or null, "time": ISO 8601, "rig", "source"}

A goal's identity is its file stem inside ``goals/``, validated like a typed name
(:meth:`GoalStore.check_name`); the ``name`` inside the sidecar is informational and never
used to build a path, so a sidecar saying ``"../victim"`` cannot make Delete or Rename touch
anything outside the folder. Sidecars that are not JSON objects, whose stem is not a valid
name, or whose image is missing are skipped and reported (:meth:`GoalStore.scan`). Images,
captured or uploaded, are read through :mod:`tactile_studio.imageio` (size caps before
decoding; grayscale and transparent images refused).
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from tactile_studio import imageio
from tactile_studio.errors import RecordingError
from tactile_studio.fileio import atomic_write_bytes
from tactile_studio.rig import MODEL_SIZE, to_model_image
from tactile_studio.studio import workspace
from tactile_studio.studio.state import StudioState
from tactile_studio.studio.strips import grid, tile
from tactile_studio.studio.workspace import Skipped

log = logging.getLogger(__name__)

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
MODEL_SUFFIX = f"_{MODEL_SIZE[0]}x{MODEL_SIZE[1]}"
MAX_UPLOAD_BYTES = 32 * 1024 * 1024  # a goal is a 240x320 frame; a photo of one is a few MB


@dataclass(frozen=True)
class Goal:
    name: str
    position_mm: tuple[float, float, float] | None
    time: str
    rig: str
    source: str = "capture"  # capture | upload


def _write_png(path: Path, rgb: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RecordingError(f"could not encode {path.name}")
    atomic_write_bytes(path, lambda f: f.write(data.tobytes()))


def _write_json(path: Path, data: dict) -> None:
    atomic_write_bytes(path, lambda f: f.write(json.dumps(data, indent=2).encode()))


def _position(value) -> tuple[float, float, float] | None:
    """A sidecar's position_mm: three finite numbers, else None (it is informational)."""
    if (isinstance(value, list) and len(value) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        return tuple(float(v) for v in value)  # type: ignore[return-value]
    return None


def decode_goal_image(content: bytes, filename: str, native_size: tuple[int, int]) -> tuple[np.ndarray, list[str]]:
    """Validate an uploaded goal image; returns (RGB uint8 at ``native_size``, warnings).

    The size in bytes and in pixels is checked before anything is decoded
    (:func:`tactile_studio.imageio.decode_image`).

    Raises:
        RecordingError: empty, too large, not an image, grayscale, transparent, or undecodable.
    """
    rgb = imageio.decode_image(content, repr(filename), max_bytes=MAX_UPLOAD_BYTES)
    warnings = []
    h, w = native_size
    if rgb.shape[:2] != (h, w):
        warnings.append(f"{filename!r} is {rgb.shape[1]}x{rgb.shape[0]}, the sensor's frames are {w}x{h}: resized")
        interp = cv2.INTER_AREA if rgb.shape[0] > h else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (w, h), interpolation=interp)
    return rgb, warnings


class GoalStore:
    """The goals folder: save, list, load, rename, delete."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def _paths(self, name: str) -> tuple[Path, Path, Path]:
        """The three files of goal ``name``, always directly inside the folder (the name is checked first)."""
        name = self.check_name(name)
        return (self.folder / f"{name}.png", self.folder / f"{name}{MODEL_SUFFIX}.png", self.folder / f"{name}.json")

    @staticmethod
    def check_name(name: str) -> str:
        """A goal name as typed, captured or found as a file stem: one plain file name, no path."""
        name = name.strip() if isinstance(name, str) else ""
        if not NAME_RE.match(name) or name.endswith(MODEL_SUFFIX):
            raise RecordingError(f"goal name {name!r}: use 1-64 letters, digits, '-', '_' or '.', starting with a "
                                 "letter or digit")
        return name

    def _is_free_name(self, name: str) -> bool:
        try:
            native, _, sidecar = self._paths(name)
        except RecordingError:
            return False
        return not (sidecar.exists() or native.exists())

    def next_name(self) -> str:
        taken = {g.name for g in self.list()}
        i = len(taken) + 1
        while f"goal-{i:03d}" in taken:
            i += 1
        return f"goal-{i:03d}"

    def save(self, frame: np.ndarray, *, name: str | None = None, position_mm=None, rig: str = "",
             source: str = "capture") -> Goal:
        """Write a goal (native PNG, 48x64 PNG, JSON sidecar); refuses to overwrite."""
        name = self.check_name(name) if name else self.next_name()
        native, small, sidecar = self._paths(name)
        if sidecar.exists() or native.exists():
            raise RecordingError(f"a goal named {name!r} exists already")
        pos = None if position_mm is None else tuple(round(float(v), 4) for v in position_mm)
        goal = Goal(name=name, position_mm=pos, time=datetime.now(timezone.utc).astimezone().isoformat(timespec="seconds"),
                    rig=rig, source=source)
        _write_png(native, frame)
        _write_png(small, to_model_image(frame))
        _write_json(sidecar, {"name": goal.name, "position_mm": None if pos is None else list(pos),
                              "time": goal.time, "rig": goal.rig, "source": goal.source})
        return goal

    def save_upload(self, content: bytes, filename: str, native_size: tuple[int, int], *, rig: str = "",
                    name: str | None = None) -> tuple[Goal, list[str]]:
        """Validate and save an uploaded image as a goal; returns (goal, warnings)."""
        frame, warnings = decode_goal_image(content, filename, native_size)
        if name is None:
            stem = re.sub(r"[^A-Za-z0-9_.-]", "-", Path(filename).stem).strip("-.")[:48]
            name = stem if self._is_free_name(stem) else None
        return self.save(frame, name=name, rig=rig, source="upload"), warnings

    def scan(self) -> tuple[list[Goal], list[Skipped]]:
        """The goals in the folder (oldest first) and the sidecars that were refused, with why.

        A goal is ``NAME.json`` + ``NAME.png`` with a valid ``NAME``; the name is the file
        stem, whatever the sidecar says.
        """
        goals, skipped = [], []
        for sidecar in sorted(self.folder.glob("*.json")):
            if sidecar.name.startswith("."):
                continue  # a writer's temporary file
            try:
                name = self.check_name(sidecar.stem)
                data = workspace.read_json_object(sidecar)
                if not (self.folder / f"{name}.png").is_file():
                    raise RecordingError(f"its image {name}.png is missing")
            except RecordingError as exc:
                skipped.append(Skipped(sidecar, str(exc)))
                continue
            if data.get("name", name) != name:
                log.warning("goal %s: its sidecar says name %r; the goal is %r (its file name)",
                            sidecar.name, data.get("name"), name)
            goals.append(Goal(name=name, position_mm=_position(data.get("position_mm")),
                              time=str(data.get("time", "")), rig=str(data.get("rig", "")),
                              source=str(data.get("source", "capture"))))
        return sorted(goals, key=lambda g: (g.time, g.name)), skipped

    def list(self) -> list[Goal]:
        return self.scan()[0]

    def load(self, name: str, *, model: bool = False) -> np.ndarray:
        """The goal's image, RGB uint8: native, or the 48x64 model image."""
        native, small, _ = self._paths(name)
        return imageio.read_image(small if model else native)

    def rename(self, old: str, new: str) -> Goal:
        """Rename goal ``old`` (its files inside the folder) to ``new``; RecordingError if either name is bad."""
        new = self.check_name(new)
        src, dst = self._paths(old), self._paths(new)
        if not src[2].is_file():
            raise RecordingError(f"no goal named {old!r}")
        if dst[2].exists() or dst[0].exists():
            raise RecordingError(f"a goal named {new!r} exists already")
        try:
            data = workspace.read_json_object(src[2])
        except RecordingError:
            data = {}  # the sidecar is rewritten below anyway
        data["name"] = new
        for a, b in zip(src[:2], dst[:2], strict=True):
            if a.exists():
                a.rename(b)
        _write_json(dst[2], data)
        src[2].unlink()
        return next(g for g in self.list() if g.name == new)

    def delete(self, name: str) -> None:
        """Remove goal ``name``: only its three files inside the folder."""
        paths = self._paths(name)
        if not paths[2].is_file():
            raise RecordingError(f"no goal named {name!r}")
        for p in paths:
            p.unlink(missing_ok=True)

    def gallery(self, active: str | None, *, cols: int = 3, scale: int = 2,
                goals: list[Goal] | None = None) -> np.ndarray:
        """Thumbnails of every goal (or of ``goals``) with its name, the active one framed in green; RGB uint8."""
        tiles = []
        for g in self.list() if goals is None else goals:
            try:
                t = tile(self.load(g.name, model=True), scale=scale, label=g.name)
            except RecordingError:
                t = tile(None, scale=scale, label=g.name)
            if g.name == active:
                cv2.rectangle(t, (0, 0), (t.shape[1] - 1, t.shape[0] - 1), (60, 220, 90), 3)
            tiles.append(t)
        if not tiles:
            return tile(None, scale=scale, label="no goals yet")
        return grid(tiles, cols=cols, gap_px=4)


NONE_OPTION = "(none)"


class GoalsPanel:
    """Capture the current frame as a goal; gallery; select the active goal; rename, delete, upload."""

    def __init__(self, gui, state: StudioState):
        self.state = state
        self.store = GoalStore(state.goals_dir)
        self._reported: set[Path] = set()  # refused goal files already announced
        self.name = gui.add_text("Name", "", hint="empty: goal-001, goal-002, ...")
        self.capture = gui.add_button("Capture goal", icon="camera")
        self.capture.on_click(lambda _: self._capture())
        self.summary = gui.add_markdown("")
        self.gallery = gui.add_image(self.store.gallery(None), format="png")
        self.active = gui.add_dropdown("Active goal", [NONE_OPTION])
        self.active.on_update(lambda _: self._select())
        self.new_name = gui.add_text("Rename to", "")
        self.rename = gui.add_button("Rename", icon="pencil")
        self.rename.on_click(lambda _: self._rename())
        self.delete = gui.add_button("Delete", icon="trash", color="red")
        self.delete.on_click(lambda _: self._delete())
        self.upload = gui.add_upload_button("Upload goal image", icon="upload", mime_type="image/*")
        self.upload.on_upload(lambda _: self._upload())
        goals = self.store.list()
        state.set_active_goal(goals[-1].name if goals else None)
        state.on("active_goal", lambda _: self.refresh())
        self.refresh()

    def refresh(self) -> None:
        goals, skipped = self.store.scan()
        self._report(skipped)
        names = [g.name for g in goals]
        active = self.state.active_goal if self.state.active_goal in names else None
        self.active.options = names or [NONE_OPTION]
        self.active.value = active or (names[0] if names else NONE_OPTION)
        self.gallery.image = self.store.gallery(active, goals=goals)
        where = ""
        if active:
            g = goals[names.index(active)]
            where = "" if g.position_mm is None else " at " + ", ".join(f"{v + 0.0:.2f}" for v in np.round(g.position_mm, 2)) + " mm"
        text = f"**Goals:** {len(goals)} saved; active: {active or 'none'}{where}"
        bad = workspace.notice(skipped, self.state.workspace, what="goal files")
        self.summary.content = f"{text}\n\n{bad}" if bad else text

    def _report(self, skipped: list[Skipped]) -> None:
        """Announce each newly refused goal file once (log + browsers); the summary lists them all."""
        new = [s for s in skipped if s.path not in self._reported]
        if new:
            self._reported |= {s.path for s in new}
            root = self.state.workspace
            self.state.notify("Skipped goal files", "; ".join(s.describe(root) for s in new), "warning")

    def _capture(self) -> None:
        frame = self.state.read_frame()
        if frame is None:
            self.state.notify("Cannot capture", self.state.why_no_rig(), "warning")
            return
        rig = self.state.rig
        position = None if rig is None else rig.stage.position_mm
        try:
            goal = self.store.save(frame, name=self.name.value or None, position_mm=position, rig=self.state.spec)
        except RecordingError as exc:
            self.state.notify("Goal not saved", str(exc), "warning")
            return
        self.name.value = ""
        self.state.set_active_goal(goal.name)
        self.state.emit("goals", goal.name)
        self.state.notify("Goal captured", f"{goal.name} saved in {self.store.folder}", "success")

    def _select(self) -> None:
        value = self.active.value
        if value != NONE_OPTION and value != self.state.active_goal:
            self.state.set_active_goal(value)

    def _rename(self) -> None:
        old = self.state.active_goal
        if old is None:
            return
        try:
            goal = self.store.rename(old, self.new_name.value)
        except RecordingError as exc:
            self.state.notify("Not renamed", str(exc), "warning")
            return
        self.new_name.value = ""
        self.state.set_active_goal(goal.name)
        self.state.emit("goals", goal.name)

    def _delete(self) -> None:
        name = self.state.active_goal
        if name is None:
            return
        try:
            self.store.delete(name)
        except RecordingError as exc:
            self.state.notify("Not deleted", str(exc), "warning")
            return
        goals = self.store.list()
        self.state.set_active_goal(goals[-1].name if goals else None)
        self.state.emit("goals", None)
        self.state.notify("Goal deleted", name, "info")

    def _upload(self) -> None:
        file = self.upload.value
        try:
            goal, warnings = self.store.save_upload(file.content, file.name, self.state.native_size,
                                                    rig=self.state.spec)
        except RecordingError as exc:
            self.state.notify("Upload refused", str(exc), "error")
            return
        for w in warnings:
            self.state.notify("Upload resized", w, "warning")
        self.state.set_active_goal(goal.name)
        self.state.emit("goals", goal.name)
        self.state.notify("Goal uploaded", goal.name, "success")
