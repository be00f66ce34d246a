"""Goals: goal tactile images on disk (:class:`GoalStore`) and the Goals panel.

A goal named ``NAME`` is three files in ``recordings/goals/``::

    NAME.png          the native frame (RGB, e.g. 240x320)
    NAME_48x64.png    the model image (area-downsampled, what the predictor compares)
    NAME.json         {"name", "position_mm": [x, y, z] or null, "time": ISO 8601, "rig", "source",
                       "task": ball | stick | die | null, "truth": {...} or null}

``truth`` is what a simulated rig knew when the goal was captured
(:func:`tactile_studio.control.episode.truth_dict`: the true pressure centroid in mm, the
die's top face, the stick's deflection, the force, plus the object's pose); a run toward
the goal scores itself with it (``l2_mm``, die success). Uploaded goals and goals captured
on hardware have none, and their runs say so. ``task`` keeps goals apart by rig: the panel
offers only the goals of the rig's task (a ball goal is never offered to MPC on the stick);
a sidecar without it (an older goal) takes the task of its ``sim:*`` rig, else counts as
unknown and stays offered, marked.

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
from tactile_studio.errors import RecordingError, RigSpecError
from tactile_studio.fileio import atomic_write_bytes
from tactile_studio.rig import MODEL_SIZE, parse_sim_spec, to_model_image
from tactile_studio.studio import workspace
from tactile_studio.studio.state import StudioState
from tactile_studio.studio.strips import PANEL_COLS, PANEL_SCALE, grid, tile
from tactile_studio.studio.uploads import (
    MAX_UPLOAD_BYTES,
    MAX_UPLOAD_PIXELS,
    PendingUpload,
    decode_goal_image,
    inspect_upload,
    watch_upload_starts,
)
from tactile_studio.studio.workspace import Skipped

log = logging.getLogger(__name__)

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
MODEL_SUFFIX = f"_{MODEL_SIZE[0]}x{MODEL_SIZE[1]}"


@dataclass(frozen=True)
class Goal:
    name: str
    position_mm: tuple[float, float, float] | None
    time: str
    rig: str
    source: str = "capture"  # capture | upload
    task: str | None = None  # ball | stick | die; None: unknown
    truth: dict | None = None  # the simulator's truth at capture (see the module docstring)


def task_of_spec(spec: str) -> str | None:
    """The task a rig spec names (``sim:ball:bench`` -> ``ball``); None for a rig.toml, an empty
    or an unreadable spec (a goal file's ``rig`` is not trusted to be valid)."""
    try:
        parsed = parse_sim_spec(spec)
    except RigSpecError:
        return None
    return None if parsed is None else parsed[0]


def offered_goals(goals: list[Goal], task: str | None) -> tuple[list[Goal], list[Goal]]:
    """(the goals a rig of ``task`` may run toward, the others). A goal of unknown task is offered."""
    if task is None:
        return list(goals), []
    mine = [g for g in goals if g.task in (None, task)]
    return mine, [g for g in goals if g.task not in (None, task)]


def capture_truth(rig) -> dict | None:
    """What a simulated rig knows now, for a goal's sidecar (None on hardware)."""
    from tactile_studio.control.episode import truth_dict

    if rig is None or not rig.is_simulated:
        return None
    gt = rig.ground_truth()
    out = truth_dict(gt)
    out["object_pos_mm"] = [round(float(v), 4) for v in gt.object_pos_mm]
    out["object_quat"] = [round(float(v), 6) for v in gt.object_quat]
    return out


def _numbers(value, n: int) -> list[float] | None:
    if (isinstance(value, list) and len(value) == n
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        return [float(v) for v in value]
    return None


def truth_from_sidecar(value) -> dict | None:
    """A sidecar's ``truth``, keeping only well-formed fields (a hand-edited one must not break a run)."""
    if not isinstance(value, dict):
        return None
    face = value.get("die_top_face")
    force = value.get("force_n")
    return {"centroid_mm": _numbers(value.get("centroid_mm"), 2),
            "die_top_face": face if isinstance(face, int) and not isinstance(face, bool) else None,
            "stick_deflection_deg": _numbers(value.get("stick_deflection_deg"), 2),
            "force_n": float(force) if isinstance(force, (int, float)) and math.isfinite(force) else None,
            "object_pos_mm": _numbers(value.get("object_pos_mm"), 3),
            "object_quat": _numbers(value.get("object_quat"), 4)}


def describe_truth(goal: Goal) -> str:
    """One line on what a goal's runs can be scored by."""
    t = goal.truth
    if not t:
        why = "uploaded" if goal.source == "upload" else "captured without a simulator"
        return f"no ground truth ({why}): its runs report the image MSE, not mm"
    parts = []
    if t.get("centroid_mm") is not None:
        parts.append("contact centre ({:+.2f}, {:+.2f}) mm".format(*t["centroid_mm"]))
    else:
        parts.append("no contact")
    if t.get("die_top_face") is not None:
        parts.append(f"die face {t['die_top_face']} on top")
    if t.get("stick_deflection_deg") is not None:
        parts.append("stick deflection ({:+.1f}, {:+.1f})°".format(*t["stick_deflection_deg"]))
    return "ground truth: " + ", ".join(parts)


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
             source: str = "capture", task: str | None = None, truth: dict | None = None) -> Goal:
        """Write a goal (native PNG, 48x64 PNG, JSON sidecar); refuses to overwrite.

        Args:
            task: the rig's task (default: the one a ``sim:*`` ``rig`` names).
            truth: :func:`capture_truth` of a simulated rig at the frame.
        """
        name = self.check_name(name) if name else self.next_name()
        native, small, sidecar = self._paths(name)
        if sidecar.exists() or native.exists():
            raise RecordingError(f"a goal named {name!r} exists already")
        pos = None if position_mm is None else tuple(round(float(v), 4) for v in position_mm)
        goal = Goal(name=name, position_mm=pos, time=datetime.now(timezone.utc).astimezone().isoformat(timespec="seconds"),
                    rig=rig, source=source, task=task or task_of_spec(rig), truth=truth)
        _write_png(native, frame)
        _write_png(small, to_model_image(frame))
        _write_json(sidecar, {"name": goal.name, "position_mm": None if pos is None else list(pos),
                              "time": goal.time, "rig": goal.rig, "source": goal.source, "task": goal.task,
                              "truth": goal.truth})
        return goal

    def upload_name(self, filename: str) -> str | None:
        """The goal name an upload takes from its file name, when that is a free, valid name."""
        stem = re.sub(r"[^A-Za-z0-9_.-]", "-", Path(filename).stem).strip("-.")[:48]
        return stem if self._is_free_name(stem) else None

    def save_upload(self, content: bytes, filename: str, native_size: tuple[int, int], *, rig: str = "",
                    name: str | None = None, task: str | None = None) -> tuple[Goal, list[str]]:
        """Validate and save an uploaded image as a goal; returns (goal, warnings)."""
        frame, warnings = decode_goal_image(content, filename, native_size)
        return self.save(frame, name=name or self.upload_name(filename), rig=rig, source="upload",
                         task=task), warnings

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
            rig = str(data.get("rig", ""))
            task = data.get("task") if isinstance(data.get("task"), str) and data.get("task") else task_of_spec(rig)
            goals.append(Goal(name=name, position_mm=_position(data.get("position_mm")),
                              time=str(data.get("time", "")), rig=rig,
                              source=str(data.get("source", "capture")), task=task,
                              truth=truth_from_sidecar(data.get("truth"))))
        return sorted(goals, key=lambda g: (g.time, g.name)), skipped

    def list(self) -> list[Goal]:
        return self.scan()[0]

    def get(self, name: str) -> Goal | None:
        """The goal named ``name`` (its sidecar read as :meth:`scan` reads it), or None."""
        name = self.check_name(name)
        return next((g for g in self.list() if g.name == name), None)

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

    def gallery(self, active: str | None, *, cols: int = PANEL_COLS, scale: int = PANEL_SCALE,
                goals: list[Goal] | None = None) -> np.ndarray:
        """Thumbnails of every goal (or of ``goals``) with its name, the active one framed in green; RGB uint8."""
        tiles = []
        for g in self.list() if goals is None else goals:
            try:
                t = tile(self.load(g.name, model=True), scale=scale, label=g.name)
            except RecordingError:
                t = tile(None, scale=scale, label=g.name)
            if g.name == active:
                cv2.rectangle(t, (0, 0), (t.shape[1] - 1, t.shape[0] - 1), (60, 220, 90), max(3, scale * 2))
            tiles.append(t)
        if not tiles:
            return tile(None, scale=scale, label="no goals yet")
        return grid(tiles, cols=cols, gap_px=2 * scale)


NONE_OPTION = "(none)"


def goal_details(goal: Goal) -> str:
    """Markdown under the active goal's image: where it came from and what scores its runs."""
    where = "uploaded" if goal.source == "upload" else "captured"
    if goal.rig:
        where += f" on `{goal.rig}`"
    if goal.position_mm is not None:
        where += " at " + ", ".join(f"{v + 0.0:.2f}" for v in np.round(goal.position_mm, 2)) + " mm"
    if goal.time:
        where += f", {goal.time.replace('T', ' ')[:19]}"
    task = f"task {goal.task}" if goal.task else "task unknown (offered on every rig)"
    return f"**{goal.name}**: {where}; {task}\n\n{describe_truth(goal)}"


class GoalsPanel:
    """Capture the current frame as a goal; the active goal, large; the goals of this rig's task;
    rename, delete; upload (checked, previewed, and used only when the user says so)."""

    def __init__(self, gui, state: StudioState):
        self.state = state
        self.store = GoalStore(state.goals_dir)
        self._reported: set[Path] = set()  # refused goal files already announced
        self.pending: PendingUpload | None = None  # an upload on show, not yet a goal
        self._progress_shown = -1.0
        self.name = gui.add_text("Name", "", hint="empty: goal-001, goal-002, ...")
        self.capture = gui.add_button("Capture goal", icon="camera",
                                      hint="the sensor's frame now; on a simulator with its ground truth")
        self.capture.on_click(lambda _: self._capture())
        self.summary = gui.add_markdown("")
        self.active = gui.add_dropdown("Active goal", [NONE_OPTION],
                                       hint=f"the goals of this rig's task ({state.task or 'unknown'}); "
                                            "MPC and the baseline run toward the active goal")
        self.active.on_update(lambda _: self._select())
        h, w = state.native_size
        self.active_image = gui.add_image(tile(None, label="no active goal"), label="Active goal", format="png")
        self.details = gui.add_markdown("")
        with gui.add_folder("All goals of this task", expand_by_default=False):
            self.gallery = gui.add_image(self.store.gallery(None), format="png")
        with gui.add_folder("Rename or delete the active goal", expand_by_default=False):
            self.new_name = gui.add_text("Rename to", "")
            self.rename = gui.add_button("Rename", icon="pencil")
            self.rename.on_click(lambda _: self._rename())
            self.delete = gui.add_button("Delete", icon="trash", color="red")
            self.delete.on_click(lambda _: self._delete())
        with gui.add_folder("Upload a goal image"):
            self.upload = gui.add_upload_button(
                "Upload goal image", icon="upload", mime_type="image/*",
                hint=f"PNG, JPEG, BMP, WebP or TIFF, colour, up to {MAX_UPLOAD_BYTES // 2**20} MB and "
                     f"{MAX_UPLOAD_PIXELS / 1e6:.0f} MP; checked and shown before it becomes a goal")
            self.upload.on_upload(lambda _: self._upload())
            self.upload_md = gui.add_markdown("")
            self.upload_bar = gui.add_progress_bar(0.0, animated=True, visible=False)
            self.preview = gui.add_image(np.zeros((h, w, 3), np.uint8), label="Uploaded image (not a goal yet)",
                                         format="png", visible=False)
            self.accept = gui.add_button("Use as goal", icon="check", color="green", visible=False,
                                         hint="save it as a goal of this task and make it the active goal")
            self.accept.on_click(lambda _: self._accept_upload())
            self.discard = gui.add_button("Discard upload", icon="x", visible=False)
            self.discard.on_click(lambda _: self._clear_upload("discarded"))
        watch_upload_starts(gui, self.upload, self._transfer_started, self._transfer_progress)
        goals = self.offered()[0]
        state.set_active_goal(goals[-1].name if goals else None)
        state.on("active_goal", lambda _: self.refresh())
        self.refresh()

    def offered(self) -> tuple[list[Goal], list[Goal], list[Skipped]]:
        """(goals of this rig's task or of unknown task, goals of other tasks, refused goal files)."""
        goals, skipped = self.store.scan()
        mine, others = offered_goals(goals, self.state.task)
        return mine, others, skipped

    def refresh(self) -> None:
        goals, others, skipped = self.offered()
        self._report(skipped)
        names = [g.name for g in goals]
        active = self.state.active_goal if self.state.active_goal in names else None
        self.active.options = names or [NONE_OPTION]
        self.active.value = active or (names[0] if names else NONE_OPTION)
        self.gallery.image = self.store.gallery(active, goals=goals)
        text = f"**Goals:** {len(goals)} saved for this rig ({self.state.task or 'task unknown'}); active: {active or 'none'}"
        if others:
            by_task: dict[str, int] = {}
            for g in others:
                by_task[g.task or "?"] = by_task.get(g.task or "?", 0) + 1
            text += ("\n\n" + f"{len(others)} goal(s) of other tasks hidden ("
                     + ", ".join(f"{t}: {n}" for t, n in sorted(by_task.items()))
                     + "): a goal shows what the sensor saw on its own object, so no controller here can reach it")
        unknown = [g.name for g in goals if g.task is None]
        if unknown and self.state.task:
            text += "\n\n" + f"task unknown, offered anyway: {', '.join(unknown[:5])}" + ("..." if len(unknown) > 5 else "")
        bad = workspace.notice(skipped, self.state.workspace, what="goal files")
        self.summary.content = f"{text}\n\n{bad}" if bad else text
        self._show_active(next((g for g in goals if g.name == active), None))

    def _show_active(self, goal: Goal | None) -> None:
        if goal is None:
            self.active_image.image = tile(None, label="no active goal: capture one")
            self.details.content = "Capture the sensor's frame as a goal, select one above, or upload an image."
            return
        try:
            image = self.store.load(goal.name)
        except RecordingError as exc:
            self.active_image.image = tile(None, label="unreadable")
            self.details.content = f"**{goal.name}**: cannot be shown: {exc}"
            return
        self.active_image.image = image
        self.details.content = goal_details(goal)

    def _report(self, skipped: list[Skipped]) -> None:
        """Announce each newly refused goal file once (log + browsers); the summary lists them all."""
        new = [s for s in skipped if s.path not in self._reported]
        if new:
            self._reported |= {s.path for s in new}
            root = self.state.workspace
            self.state.notify("Skipped goal files", "; ".join(s.describe(root) for s in new), "warning")

    def _capture(self) -> None:
        frame = self.state.read_frame()
        rig = self.state.rig
        if frame is None or rig is None:
            self.state.notify("Cannot capture", self.state.why_no_rig(), "warning")
            return
        try:
            truth = capture_truth(rig)  # right after the frame: what the simulator knew there
            goal = self.store.save(frame, name=self.name.value or None, position_mm=rig.stage.position_mm,
                                   rig=self.state.spec, task=self.state.task, truth=truth)
        except RecordingError as exc:
            self.state.notify("Goal not saved", str(exc), "warning")
            return
        self.name.value = ""
        self.state.set_active_goal(goal.name)
        self.state.emit("goals", goal.name)
        self.state.notify("Goal captured", f"{goal.name} saved in {self.store.folder}"
                          + ("" if truth is None else " with the simulator's ground truth"), "success")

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
        goals = self.offered()[0]
        self.state.set_active_goal(goals[-1].name if goals else None)
        self.state.emit("goals", None)
        self.state.notify("Goal deleted", name, "info")

    # -- uploads: received, checked and previewed; a goal only when the user says so ----------
    def _set_progress(self, fraction: float, text: str) -> None:
        self.upload_bar.visible = True
        self.upload_bar.value = 100.0 * min(1.0, max(0.0, fraction))
        self.upload_md.content = text

    def _transfer_started(self, filename: str, size_bytes: int) -> bool:
        """The browser announced an upload (its size, before any byte): False refuses it at once."""
        mb = size_bytes / 2**20
        if size_bytes > MAX_UPLOAD_BYTES:
            why = (f"{filename!r} is {mb:.1f} MB; goal images over {MAX_UPLOAD_BYTES // 2**20} MB are refused "
                   "before they are received (nothing is kept)")
            self.upload_bar.visible = False
            self.upload_md.content = f"**Upload refused:** {why}"
            self.state.notify("Upload refused", why, "error")
            return False
        self._progress_shown = 0.0
        self._set_progress(0.0, f"receiving {filename!r} ({mb:.1f} MB)...")
        return True

    def _transfer_progress(self, filename: str, done_bytes: int, size_bytes: int) -> None:
        fraction = done_bytes / size_bytes if size_bytes else 1.0
        if fraction - self._progress_shown >= 0.05:  # a bar update per 5 %, not per 512 kB part
            self._progress_shown = fraction
            self._set_progress(0.6 * fraction, f"receiving {filename!r}: {done_bytes / 2**20:.1f} of "
                                               f"{size_bytes / 2**20:.1f} MB")

    def _upload(self) -> None:
        file = self.upload.value
        background = self.state.sample().background  # the no-contact frame the upload is compared with
        try:
            pending = inspect_upload(file.content, file.name, self.state.native_size, background,
                                     progress=lambda f, text: self._set_progress(0.6 + 0.4 * f, text + "..."))
        except RecordingError as exc:
            self.upload_bar.visible = False
            self.upload_md.content = f"**Upload refused:** {exc}"
            self.state.notify("Upload refused", str(exc), "error")
            return
        self.pending = pending
        self.upload_bar.visible = False
        self.preview.image = pending.frame
        self.preview.visible = self.accept.visible = self.discard.visible = True
        lines = [f"**{pending.filename}** ({pending.size_bytes / 2**20:.2f} MB) passed the checks; it is not a "
                 "goal yet: **Use as goal** saves it for this task and makes it the active goal. "
                 "An uploaded goal has no ground truth: its runs report the image MSE, not mm."]
        lines += [f"- {'**warning:** ' if pending.suspect and 'differs' in n else ''}{n}" for n in pending.notes]
        self.upload_md.content = "\n".join(lines)
        if pending.suspect:
            self.state.notify("Check the upload", pending.notes[-1], "warning")

    def _accept_upload(self) -> None:
        pending = self.pending
        if pending is None:
            return
        try:
            goal = self.store.save(pending.frame, name=self.store.upload_name(pending.filename), rig=self.state.spec,
                                   source="upload", task=self.state.task)
        except RecordingError as exc:
            self.state.notify("Goal not saved", str(exc), "warning")
            return
        self._clear_upload(f"saved as goal **{goal.name}** (active)")
        self.state.set_active_goal(goal.name)
        self.state.emit("goals", goal.name)
        self.state.notify("Goal uploaded", f"{goal.name} is the active goal", "success")

    def _clear_upload(self, what: str) -> None:
        self.pending = None
        self.preview.visible = self.accept.visible = self.discard.visible = False
        self.upload_bar.visible = False
        self.upload_md.content = f"last upload: {what}"
