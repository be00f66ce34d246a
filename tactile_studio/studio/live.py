"""Live sensor: the native frame (or its difference to the background, with the pressure
centroid), the 48x64 model image beside it, and the contact level as a number.

The panel draws whatever :class:`~tactile_studio.studio.state.Sample` the render thread
hands it; it never reads the rig itself.
"""

from __future__ import annotations

import cv2
import numpy as np

from tactile_studio.rig import to_model_image
from tactile_studio.rig.guard import deviation
from tactile_studio.rig.images import pressure_centroid_px
from tactile_studio.studio.state import Sample

MODEL_SCALE = 3  # the 48x64 image shown at 144x192, nearest neighbour
DIFF_GAIN = 4.0  # the difference view multiplies |frame - background| by this


def difference_view(frame: np.ndarray, background: np.ndarray, *, gain: float = DIFF_GAIN) -> np.ndarray:
    """``|frame - background|`` amplified, RGB uint8 (H, W, 3)."""
    diff = cv2.absdiff(frame, background)
    return cv2.convertScaleAbs(diff, alpha=gain)


def draw_centroid(image: np.ndarray, centroid_px, *, color=(255, 60, 60)) -> np.ndarray:
    """A crosshair at ``(col, row)`` (in place, returned)."""
    if centroid_px is not None:
        c = (int(round(centroid_px[0])), int(round(centroid_px[1])))
        cv2.drawMarker(image, c, color, markerType=cv2.MARKER_CROSS, markerSize=22, thickness=2)
        cv2.circle(image, c, 9, color, 1, cv2.LINE_AA)
    return image


def contact_text(force_n: float | None, frame: np.ndarray | None, background: np.ndarray | None) -> str:
    """The load cell in newtons where there is one, else the image-based contact level (0-255)."""
    if force_n is not None:
        return f"**Force:** {force_n:.2f} N"
    if frame is None or background is None:
        return "**Contact:** -"
    return f"**Contact level:** {deviation(frame, background):.0f} / 255 (image change)"


NO_FRAME_TEXT = {"lent": "hardware lent to a job", "fault": "rig disconnected: press Unlock"}


def lent_placeholder(shape: tuple[int, int], text: str = NO_FRAME_TEXT["lent"]) -> np.ndarray:
    img = np.full((*shape, 3), 35, np.uint8)
    cv2.putText(img, text, (10, shape[0] // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (230, 230, 230), 1, cv2.LINE_AA)
    return img


class LivePanel:
    """The live images and contact level. :meth:`update` runs in the render thread."""

    def __init__(self, gui, native_size: tuple[int, int]):
        h, w = native_size
        self.frame = gui.add_image(np.zeros((h, w, 3), np.uint8), label="Sensor (native)", format="jpeg",
                                   jpeg_quality=85)
        self.model = gui.add_image(np.zeros((48 * MODEL_SCALE, 64 * MODEL_SCALE, 3), np.uint8),
                                   label="Model image (48x64)", format="jpeg", jpeg_quality=92)
        self.diff = gui.add_checkbox("Difference to background", False,
                                     hint="show |frame - background| x4 with the pressure centroid")
        self.contact = gui.add_markdown("**Force:** -")
        self._contact_text = ""
        self._placeholder: str | None = None  # the no-frame text on show
        self.frames_shown = 0

    def update(self, sample: Sample) -> None:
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

    def _set_contact(self, text: str) -> None:
        if text != self._contact_text:  # markdown updates only when the number changes
            self._contact_text = text
            self.contact.content = text
