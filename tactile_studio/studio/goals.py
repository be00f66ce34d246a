"""The Goals panel: capture, choose, rename, delete (to the trash, with Undo) and upload goal images;
the goals' gallery.

The goals themselves (three files per goal in ``recordings/goals/``, the simulator's truth in
the sidecar, goals kept apart by task) live in :mod:`tactile_studio.control.goals`, the store
``tactile-studio goals`` uses too; this module draws them. The panel offers only the goals of
the rig's task (:func:`offered_goals`); goals of unknown task stay offered, marked. Uploads are
checked and previewed (:mod:`tactile_studio.studio.uploads`) and become goals only on request.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from tactile_studio.control.goals import (
    MAX_UPLOAD_BYTES,
    MAX_UPLOAD_PIXELS,
    Goal,
    GoalStore,
    capture_truth,
    describe_truth,
    offered_goals,
)
from tactile_studio.errors import RecordingError
from tactile_studio.fileio import Skipped
from tactile_studio.studio import workspace
from tactile_studio.studio.state import StudioState
from tactile_studio.studio.strips import PANEL_COLS, PANEL_SCALE, grid, tile
from tactile_studio.studio.uploads import PendingUpload, inspect_upload, watch_upload_starts

__all__ = ["NONE_OPTION", "GoalsPanel", "draw_gallery", "goal_details"]


def draw_gallery(store: GoalStore, active: str | None, *, cols: int = PANEL_COLS, scale: int = PANEL_SCALE,
            goals: list[Goal] | None = None) -> np.ndarray:
    """Thumbnails of every goal in ``store`` (or of ``goals``) with its name, the active one framed
    in green; RGB uint8. A goal whose image cannot be read shows as an empty tile."""
    tiles = []
    for g in store.list() if goals is None else goals:
        try:
            t = tile(store.load(g.name, model=True), scale=scale, label=g.name)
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
            self.gallery = gui.add_image(draw_gallery(self.store, None), format="png")
        with gui.add_folder("Rename or delete the active goal", expand_by_default=False):
            self.new_name = gui.add_text("Rename to", "")
            self.rename = gui.add_button("Rename", icon="pencil")
            self.rename.on_click(lambda _: self._rename())
            self.delete = gui.add_button("Delete", icon="trash", color="red",
                                         hint="moves the goal to goals/.trash; Undo brings it back")
            self.delete.on_click(lambda _: self._delete())
        self.deleted: list[str] = []  # trash entries this session deleted, newest last (what Undo restores)
        self.undo = gui.add_button("Undo delete", icon="arrow-back-up", visible=False,
                                   hint="bring the last deleted goal back from goals/.trash")
        self.undo.on_click(lambda _: self._undo_delete())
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
            self.upload_name = gui.add_text("Goal name", "", visible=False,
                                            hint="the name it is saved under (from the file name; change it here)")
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
        self.gallery.image = draw_gallery(self.store, active, goals=goals)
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
            entry = self.store.delete(name)
        except (RecordingError, OSError) as exc:
            self.state.notify("Not deleted", str(exc), "warning")
            return
        self.deleted.append(entry)
        self._show_undo()
        goals = self.offered()[0]
        self.state.set_active_goal(goals[-1].name if goals else None)
        self.state.emit("goals", None)
        self.state.notify("Goal deleted", f"{name} moved to {self.store.trash.name}/ in the goals folder; "
                          "Undo delete brings it back", "info")

    def _show_undo(self) -> None:
        if self.deleted:
            self.undo.label = f"Undo delete of {self.deleted[-1].split('-', 1)[1]}"
        self.undo.visible = bool(self.deleted)

    def _undo_delete(self) -> None:
        if not self.deleted:
            return
        try:
            goal = self.store.restore(self.deleted[-1])
        except (RecordingError, OSError) as exc:
            self.state.notify("Not restored", str(exc), "warning")
            return
        self.deleted.pop()
        self._show_undo()
        self.state.set_active_goal(goal.name)
        self.state.emit("goals", goal.name)
        self.state.notify("Goal restored", f"{goal.name} is back (the active goal)", "success")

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
            self._hide_pending()  # nothing stale stays on show to be saved by mistake
            self.upload_md.content = f"**Upload refused:** {why}"
            self.state.notify("Upload refused", why, "error")
            return False
        self._hide_pending()  # a new upload replaces the one on show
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
            self._hide_pending()  # the previous preview and its "Use as goal" go: a refused upload saves nothing
            self.upload_md.content = f"**Upload refused:** {exc}"
            self.state.notify("Upload refused", str(exc), "error")
            return
        self.pending = pending
        self.upload_bar.visible = False
        self.preview.image = pending.frame
        self.upload_name.value = self.store.upload_name(pending.filename) or self.store.next_name()
        self.preview.visible = self.accept.visible = self.discard.visible = self.upload_name.visible = True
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
            goal = self.store.save(pending.frame, name=self.upload_name.value.strip() or None, rig=self.state.spec,
                                   source="upload", task=self.state.task)
        except RecordingError as exc:
            self.state.notify("Goal not saved", str(exc), "warning")  # the preview stays: change the name
            return
        self._clear_upload(f"saved as goal **{goal.name}** (active)")
        self.state.set_active_goal(goal.name)
        self.state.emit("goals", goal.name)
        self.state.notify("Goal uploaded", f"{goal.name} is the active goal", "success")

    def _hide_pending(self) -> None:
        """No upload on show: its preview, name and buttons hidden, nothing left to save."""
        self.pending = None
        self.preview.visible = self.accept.visible = self.discard.visible = self.upload_name.visible = False
        self.upload_bar.visible = False

    def _clear_upload(self, what: str) -> None:
        self._hide_pending()
        self.upload_md.content = f"last upload: {what}"
