"""Live sensor: the native frame (or its difference to the background, with the pressure
centroid), the 48x64 model image beside it, and the contact level as a number; and the goal
view: goal | live | difference, large, with the live distance to the active goal.

The panel draws whatever :class:`~tactile_studio.studio.state.Sample` the render thread
hands it; it never reads the rig itself. The goal view is a floating window over the 3D
scene (the live column is 360 px wide and must keep STOP in sight; three frames side by
side need about 650 px), shown once the panel follows the studio's goals
(:meth:`LivePanel.follow_goals`, or ``LivePanel(..., state=state)``). Its distance is the
image MSE to the goal at the model size (what MPC minimises, :func:`~tactile_studio.control.
episode.image_mse`) and, where the sensor's mm/px is known, the distance between the
pressure centroids of goal and frame (the centroid of the squared difference to the
no-contact frame, :func:`~tactile_studio.rig.images.pressure_centroid_px`) in mm.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import cv2
import numpy as np

from tactile_studio.control.episode import RunConfig
from tactile_studio.control.records import image_mse
from tactile_studio.errors import RecordingError
from tactile_studio.rig import to_model_image
from tactile_studio.rig.guard_config import deviation
from tactile_studio.rig.images import pressure_centroid_px
from tactile_studio.studio.liveimage import LiveImage
from tactile_studio.studio.state import Sample
from tactile_studio.studio.strips import BACKGROUND, hstack, labelled

log = logging.getLogger(__name__)

MODEL_SCALE = 3  # the 48x64 image shown at 144x192, nearest neighbour
DIFF_GAIN = 4.0  # the difference view multiplies |frame - background| by this
GOAL_VIEW_EVERY = 6  # the goal view is redrawn every 6th live frame (~5 Hz): a comparison, not a video,
# and each redraw costs the browser a decode and a layout (a loaded machine felt 10 Hz)
GOAL_TEXT_EVERY_S = 0.5  # the distance line changes at most twice a second (the noise moves its last digit)
GOAL_VIEW_LABEL = "Goal, live and difference"  # the goal view picture's accessible name
GOAL_VIEW_WIDTH_PX = 620  # the floating window's width: it fits between the two docked columns at 1400 px
CONTACT_LEVEL = RunConfig().contact_deviation  # below this image change (levels) a frame shows no contact
GOAL_COLOR = (60, 220, 90)  # the goal's centroid, drawn on every tile
NOW_COLOR = (255, 60, 60)  # the live frame's centroid


def difference_view(frame: np.ndarray, background: np.ndarray, *, gain: float = DIFF_GAIN) -> np.ndarray:
    """``|frame - background|`` amplified, RGB uint8 (H, W, 3)."""
    diff = cv2.absdiff(frame, background)
    return cv2.convertScaleAbs(diff, alpha=gain)


def draw_centroid(image: np.ndarray, centroid_px, *, color=(255, 60, 60), size_px: int = 22) -> np.ndarray:
    """A crosshair at ``(col, row)`` (in place, returned)."""
    if centroid_px is not None:
        c = (int(round(centroid_px[0])), int(round(centroid_px[1])))
        cv2.drawMarker(image, c, color, markerType=cv2.MARKER_CROSS, markerSize=size_px, thickness=2)
        cv2.circle(image, c, max(3, size_px * 9 // 22), color, 1, cv2.LINE_AA)
    return image


def sensor_mm_per_px(rig) -> float | None:
    """Millimetres per native pixel where the sensor says (the simulated GelSight: 0.1), else None."""
    sensor = getattr(rig, "sensor", None)
    for owner in (sensor, getattr(sensor, "grid", None)):
        value = getattr(owner, "mm_per_px", None)
        if isinstance(value, (int, float)) and value > 0:
            return float(value)
    return None


def contact_centroid_px(frame: np.ndarray, background: np.ndarray) -> np.ndarray | None:
    """The pressure centroid ``(col, row)`` of a frame that shows a contact, else None (noise has a centroid too)."""
    if deviation(frame, background) < CONTACT_LEVEL:
        return None
    return pressure_centroid_px(frame, background)


@dataclass(frozen=True)
class GoalDistance:
    """How far the live frame is from the goal."""

    mse: float  # image MSE at the model size, [0, 1] units (what MPC minimises)
    centroid_px: float | None  # pressure-centroid distance in native pixels; None without two contacts
    centroid_mm: float | None  # the same in mm, where the sensor's mm/px is known
    goal_contact: bool
    now_contact: bool

    def text(self, name: str) -> str:
        parts = [f"image MSE **{self.mse:.5f}**"]
        if self.centroid_mm is not None:
            parts.append(f"pressure centre **{self.centroid_mm:.2f} mm** apart")
        elif self.centroid_px is not None:
            parts.append(f"pressure centre {self.centroid_px:.1f} px apart (this sensor's mm/px is unknown)")
        elif not self.goal_contact:
            parts.append("the goal shows no contact")
        elif not self.now_contact:
            parts.append("no contact now")
        return f"**Distance to {name}:** " + " · ".join(parts)


def goal_distance(goal: np.ndarray, frame: np.ndarray, background: np.ndarray | None, *,
                  goal_centroid_px=None, mm_per_px: float | None = None) -> tuple[GoalDistance, np.ndarray | None]:
    """(distance, the frame's centroid ``(col, row)`` or None); ``goal_centroid_px`` as :func:`contact_centroid_px`."""
    now_c = None if background is None else contact_centroid_px(frame, background)
    px = None
    if now_c is not None and goal_centroid_px is not None:
        px = float(np.hypot(*(np.asarray(now_c) - np.asarray(goal_centroid_px))))
    mm = None if px is None or mm_per_px is None else px * mm_per_px
    return GoalDistance(mse=image_mse(goal, frame), centroid_px=px, centroid_mm=mm,
                        goal_contact=goal_centroid_px is not None, now_contact=now_c is not None), now_c


def goal_view_image(goal: np.ndarray, frame: np.ndarray | None, *, goal_c=None, now_c=None,
                    name: str = "goal", note: str | None = None) -> np.ndarray:
    """goal | live | |live - goal| x4 at the native size, labelled, centroids marked; RGB uint8."""
    goal_tile = draw_centroid(goal.copy(), goal_c, color=GOAL_COLOR)
    if frame is None:
        blank = lent_placeholder(goal.shape[:2], note or NO_FRAME_TEXT["lent"])
        tiles = [labelled(goal_tile, f"goal: {name}"), labelled(blank, "live"), labelled(blank.copy(), "difference")]
        return hstack(tiles, gap_px=8)
    if frame.shape != goal.shape:
        frame = cv2.resize(frame, (goal.shape[1], goal.shape[0]), interpolation=cv2.INTER_AREA)
    live = draw_centroid(frame.copy(), now_c, color=NOW_COLOR)
    draw_centroid(live, goal_c, color=GOAL_COLOR, size_px=12)
    diff = difference_view(frame, goal)
    draw_centroid(diff, goal_c, color=GOAL_COLOR)
    draw_centroid(diff, now_c, color=NOW_COLOR)
    if goal_c is not None and now_c is not None:
        cv2.line(diff, tuple(int(round(v)) for v in goal_c), tuple(int(round(v)) for v in now_c), (255, 255, 255), 1,
                 cv2.LINE_AA)
    return hstack([labelled(goal_tile, f"goal: {name}"), labelled(live, "live"),
                   labelled(diff, f"|live - goal| x{DIFF_GAIN:g}")], gap_px=8)


def contact_text(force_n: float | None, frame: np.ndarray | None, background: np.ndarray | None) -> str:
    """The load cell in newtons where there is one, else the image-based contact level (0-255)."""
    if force_n is not None:
        return f"**Force:** {force_n:.2f} N"
    if frame is None or background is None:
        return "**Contact:** -"
    return f"**Contact level:** {deviation(frame, background):.0f} / 255 (image change)"


NO_FRAME_TEXT = {"lent": "hardware lent to a job", "fault": "rig disconnected: press Unlock"}


PLACEHOLDER_MARGIN_PX = 10


def lent_placeholder(shape: tuple[int, int], text: str = NO_FRAME_TEXT["lent"], *, scale: float = 0.6) -> np.ndarray:
    """A dark (h, w) RGB image with ``text`` in it, whole: at ``scale`` where it fits, else on
    more lines (at word breaks), else smaller; never cut at the right edge."""
    h, w = shape
    img = np.full((h, w, 3), 35, np.uint8)
    room = w - 2 * PLACEHOLDER_MARGIN_PX
    font = cv2.FONT_HERSHEY_SIMPLEX

    def width(line: str, s: float) -> int:
        return cv2.getTextSize(line, font, s, 1 if s < 1 else 2)[0][0]

    def wrapped(s: float) -> list[str]:
        lines: list[str] = []
        for word in text.split():
            if lines and width(f"{lines[-1]} {word}", s) <= room:
                lines[-1] = f"{lines[-1]} {word}"
            else:
                lines.append(word)
        return lines

    lines = wrapped(scale)
    line_h = lambda s: int(cv2.getTextSize("Ag", font, s, 1)[0][1] * 1.8)  # noqa: E731
    while scale > 0.3 and (max(width(line, scale) for line in lines) > room or len(lines) * line_h(scale) > h - 4):
        scale *= 0.9
        lines = wrapped(scale)
    top = (h - len(lines) * line_h(scale)) // 2 + int(line_h(scale) * 0.75)
    for i, line in enumerate(lines):
        cv2.putText(img, line, (PLACEHOLDER_MARGIN_PX, top + i * line_h(scale)), font, scale, (230, 230, 230),
                    1 if scale < 1 else 2, cv2.LINE_AA)
    return img


class GoalView:
    """The floating goal | live | difference window and its distance line (drawn by :class:`LivePanel`)."""

    def __init__(self, gui, native_size: tuple[int, int]):
        h, w = native_size
        self.window = gui.add_panel(visible=False)
        with self.window.add_tab("Goal | live | difference", "target"):
            self.distance = gui.add_markdown("**Distance to the goal:** -")
            # a LiveImage, not gui.add_image: a new <img> picture 5 times a second fills the browser's
            # decode cache with 1 MB pictures (see studio/liveimage.py)
            self.image = LiveImage(gui, np.full((h, 3 * w + 16, 3), BACKGROUND, np.uint8), label=GOAL_VIEW_LABEL,
                                   caption=False, format="jpeg", jpeg_quality=85, enlarge=True)
            gui.add_markdown("green: the goal's pressure centre, red: the live one (centroid of the squared "
                             "difference to the no-contact frame); click the image to enlarge it")
        self.window.float(x=8, y=-8, width=GOAL_VIEW_WIDTH_PX)
        self.name: str | None = None
        self.goal: np.ndarray | None = None  # native RGB uint8
        self._goal_c_for: tuple[int, np.ndarray | None] | None = None  # (id(background), centroid)
        self.mm_per_px: float | None = None
        self.last: GoalDistance | None = None
        self._text = ""
        self._text_at = 0.0  # time.monotonic() of the last distance-line update
        self._placeholder: str | None = None

    def set_goal(self, name: str | None, image: np.ndarray | None) -> None:
        self.name, self.goal, self._goal_c_for = name, image, None
        self._placeholder = None
        if image is None:
            self.last = None
            self._set_text("**No active goal:** capture or select one in the Goals tab")
            self.image.image = lent_placeholder((80, self.image.image.shape[1]),
                                                "no active goal: capture or select one in the Goals tab", scale=1.4)

    def _goal_centroid(self, background: np.ndarray | None):
        if background is None or self.goal is None:
            return None
        if self._goal_c_for is None or self._goal_c_for[0] != id(background):
            self._goal_c_for = (id(background), contact_centroid_px(self.goal, background))
        return self._goal_c_for[1]

    def update(self, sample: Sample) -> None:
        goal, name = self.goal, self.name
        if goal is None:
            return
        goal_c = self._goal_centroid(sample.background)
        if sample.frame is None:
            text = NO_FRAME_TEXT.get(sample.stage_state, NO_FRAME_TEXT["lent"])
            if self._placeholder != text:
                self._placeholder = text
                self.image.image = goal_view_image(goal, None, goal_c=goal_c, name=name, note=text)
                self._set_text(f"**Distance to {name}:** - ({text})")
            return
        self._placeholder = None
        frame = sample.frame
        if frame.shape != goal.shape:
            frame = cv2.resize(frame, (goal.shape[1], goal.shape[0]), interpolation=cv2.INTER_AREA)
        dist, now_c = goal_distance(goal, frame, sample.background, goal_centroid_px=goal_c, mm_per_px=self.mm_per_px)
        self.last = dist
        self.image.image = goal_view_image(goal, frame, goal_c=goal_c, now_c=now_c, name=name)
        if time.monotonic() - self._text_at >= GOAL_TEXT_EVERY_S:
            self._set_text(dist.text(name))

    def _set_text(self, text: str) -> None:
        if text != self._text:
            self._text, self._text_at = text, time.monotonic()
            self.distance.content = text


class LivePanel:
    """The live images and contact level, and the goal view. :meth:`update` runs in the render thread.

    Args:
        gui: the server's GUI, inside the live column.
        native_size: (H, W) of the sensor's frames.
        state: the studio's state; with it the goal view follows the active goal
            (the same as calling :meth:`follow_goals` later).
    """

    def __init__(self, gui, native_size: tuple[int, int], state=None):
        h, w = native_size
        # LiveImage, not gui.add_image: 30 pictures a second through viser's image element end in
        # React error #185 on a busy page, and every <img> picture stays decoded in the browser's
        # cache (see studio/liveimage.py)
        self.frame = LiveImage(gui, np.zeros((h, w, 3), np.uint8), label="Sensor (native)", format="jpeg",
                               jpeg_quality=85)
        self.model = LiveImage(gui, np.zeros((48 * MODEL_SCALE, 64 * MODEL_SCALE, 3), np.uint8),
                               label="Model image (48x64)", format="jpeg", jpeg_quality=92)
        self.diff = gui.add_checkbox("Difference to background", False,
                                     hint="show |frame - background| x4 with the pressure centroid")
        self.contact = gui.add_markdown("**Force:** -")
        self._contact_text = ""
        self._placeholder: str | None = None  # the no-frame text on show
        self.frames_shown = 0
        self._ticks = 0  # render-thread calls, frame or not (the goal view draws on every GOAL_VIEW_EVERY-th)
        self.goal_view = GoalView(gui, native_size)
        self.goals_state = None
        # a collection on its own simulated rig: its throttled preview replaces the studio's frames
        self.watch = getattr(state, "collection", None)
        self._preview = None  # the collection's frame on show
        if state is not None:
            self.follow_goals(state)

    def follow_goals(self, state) -> None:
        """Show the goal view and keep it on the studio's active goal (its rename and delete too)."""
        from tactile_studio.control.goals import GoalStore

        self.goals_state = state
        self.goal_view.mm_per_px = sensor_mm_per_px(state.rig)
        store = GoalStore(state.goals_dir)

        def load(_=None) -> None:
            name = state.active_goal
            image = None
            if name is not None:
                try:
                    image = store.load(name)
                except RecordingError as exc:
                    log.warning("goal view: cannot show goal %s: %s", name, exc)
                    name = None
            self.goal_view.set_goal(name, image)

        state.on("active_goal", load)
        state.on("goals", load)
        load()
        self.goal_view.window.visible = True

    def update(self, sample: Sample) -> None:
        self._ticks += 1
        if self.goals_state is not None and self._ticks % GOAL_VIEW_EVERY == 1:
            self.goal_view.update(sample)
        if self._show_preview():
            return
        if sample.frame is None:
            text = NO_FRAME_TEXT.get(sample.stage_state, NO_FRAME_TEXT["lent"])
            if self._placeholder != text:  # the same picture 30 times a second would only load the link
                self._placeholder = text
                self.frame.image = lent_placeholder(self.frame.image.shape[:2], text)
            self._set_contact(f"**Contact:** {text}")
            return
        self._placeholder = None
        frame, background = sample.frame, sample.background
        if self.diff.value and background is not None:
            shown = difference_view(frame, background)
            draw_centroid(shown, pressure_centroid_px(frame, background))
        else:
            shown = frame
        self.frame.image = shown
        small = to_model_image(frame)
        self.model.image = cv2.resize(small, (64 * MODEL_SCALE, 48 * MODEL_SCALE), interpolation=cv2.INTER_NEAREST)
        self._set_contact(contact_text(sample.force_n, frame, background))
        self.frames_shown += 1

    def _show_preview(self) -> bool:
        """Show a running collection's newest frame (throttled by the watch) and where it is; False: none."""
        preview = None if self.watch is None else self.watch.preview()
        if preview is None:
            self._preview = None
            return False
        if preview is not self._preview:
            self._preview = preview
            self.frame.image = preview.frame
            small = to_model_image(preview.frame)
            self.model.image = cv2.resize(small, (64 * MODEL_SCALE, 48 * MODEL_SCALE),
                                          interpolation=cv2.INTER_NEAREST)
            self.frames_shown += 1
        self._set_contact(preview.text())
        return True

    def _set_contact(self, text: str) -> None:
        if text != self._contact_text:  # markdown updates only when the number changes
            self._contact_text = text
            self.contact.content = text
