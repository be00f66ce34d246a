"""Goals: goal tactile images on disk (:class:`GoalStore`) and the Goals panel.

A goal named ``NAME`` is three files in ``recordings/goals/``::

    NAME.png          the native frame (RGB, e.g. 240x320)
    NAME_48x64.png    the model image (area-downsampled, what the predictor compares)
    NAME.json         {"name", "position_mm": [x, y, z] or null, "time": ISO 8601, "rig", "source"}
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from tactile_studio.errors import RecordingError
from tactile_studio.rig import MODEL_SIZE, to_model_image
from tactile_studio.studio.state import StudioState
from tactile_studio.studio.strips import grid, tile

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
MODEL_SUFFIX = f"_{MODEL_SIZE[0]}x{MODEL_SIZE[1]}"
# file signatures of the formats OpenCV decodes
_MAGIC = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"BM", b"II*\x00", b"MM\x00*", b"RIFF")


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
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data.tobytes())
    tmp.replace(path)


def decode_goal_image(content: bytes, filename: str, native_size: tuple[int, int]) -> tuple[np.ndarray, list[str]]:
    """Validate an uploaded goal image; returns (RGB uint8 at ``native_size``, warnings).

    Raises:
        RecordingError: not an image file, or an image that does not decode.
    """
    if not content:
        raise RecordingError(f"{filename!r} is empty")
    if not content.startswith(_MAGIC):
        raise RecordingError(f"{filename!r} is not an image (expected PNG, JPEG, BMP, TIFF or WebP)")
    bgr = cv2.imdecode(np.frombuffer(content, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.size == 0:
        raise RecordingError(f"{filename!r} looks like an image but cannot be decoded (truncated or corrupt?)")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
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
        return (self.folder / f"{name}.png", self.folder / f"{name}{MODEL_SUFFIX}.png", self.folder / f"{name}.json")

    @staticmethod
    def check_name(name: str) -> str:
        name = name.strip()
        if not NAME_RE.match(name) or name.endswith(MODEL_SUFFIX):
            raise RecordingError(f"goal name {name!r}: use 1-64 letters, digits, '-', '_' or '.', starting with a "
                                 "letter or digit")
        return name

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
        sidecar.write_text(json.dumps({"name": goal.name, "position_mm": None if pos is None else list(pos),
                                       "time": goal.time, "rig": goal.rig, "source": goal.source}, indent=2))
        return goal

    def save_upload(self, content: bytes, filename: str, native_size: tuple[int, int], *, rig: str = "",
                    name: str | None = None) -> tuple[Goal, list[str]]:
        """Validate and save an uploaded image as a goal; returns (goal, warnings)."""
        frame, warnings = decode_goal_image(content, filename, native_size)
        if name is None:
            stem = re.sub(r"[^A-Za-z0-9_.-]", "-", Path(filename).stem).strip("-.")[:48]
            name = stem if stem and NAME_RE.match(stem) and not self._paths(stem)[2].exists() else None
        return self.save(frame, name=name, rig=rig, source="upload"), warnings

    def list(self) -> list[Goal]:
        goals = []
        for sidecar in self.folder.glob("*.json"):
            try:
                data = json.loads(sidecar.read_text())
                pos = data.get("position_mm")
                goals.append(Goal(name=str(data["name"]), position_mm=None if pos is None else tuple(pos),
                                  time=str(data.get("time", "")), rig=str(data.get("rig", "")),
                                  source=str(data.get("source", "capture"))))
            except (OSError, ValueError, KeyError, TypeError):
                continue  # a foreign or broken file is not a goal
        return sorted(goals, key=lambda g: (g.time, g.name))

    def load(self, name: str, *, model: bool = False) -> np.ndarray:
        """The goal's image, RGB uint8: native, or the 48x64 model image."""
        native, small, _ = self._paths(name)
        path = small if model else native
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise RecordingError(f"goal image {path} is missing or unreadable")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def rename(self, old: str, new: str) -> Goal:
        new = self.check_name(new)
        src, dst = self._paths(old), self._paths(new)
        if not src[2].exists():
            raise RecordingError(f"no goal named {old!r}")
        if dst[2].exists() or dst[0].exists():
            raise RecordingError(f"a goal named {new!r} exists already")
        data = json.loads(src[2].read_text())
        data["name"] = new
        for a, b in zip(src[:2], dst[:2], strict=True):
            if a.exists():
                a.rename(b)
        dst[2].write_text(json.dumps(data, indent=2))
        src[2].unlink()
        return next(g for g in self.list() if g.name == new)

    def delete(self, name: str) -> None:
        paths = self._paths(name)
        if not paths[2].exists():
            raise RecordingError(f"no goal named {name!r}")
        for p in paths:
            p.unlink(missing_ok=True)

    def gallery(self, active: str | None, *, cols: int = 3, scale: int = 2) -> np.ndarray:
        """Thumbnails of every goal with its name, the active one framed in green; RGB uint8."""
        tiles = []
        for g in self.list():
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
        goals = self.store.list()
        names = [g.name for g in goals]
        active = self.state.active_goal if self.state.active_goal in names else None
        self.active.options = names or [NONE_OPTION]
        self.active.value = active or (names[0] if names else NONE_OPTION)
        self.gallery.image = self.store.gallery(active)
        where = ""
        if active:
            g = goals[names.index(active)]
            where = "" if g.position_mm is None else " at " + ", ".join(f"{v + 0.0:.2f}" for v in np.round(g.position_mm, 2)) + " mm"
        self.summary.content = f"**Goals:** {len(goals)} saved; active: {active or 'none'}{where}"

    def _capture(self) -> None:
        frame = self.state.read_frame()
        if frame is None:
            self.state.notify("Cannot capture", "the hardware is lent to a job", "warning")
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
        self.store.delete(name)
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
