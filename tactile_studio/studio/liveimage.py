"""A GUI picture that changes many times a second (the live sensor frames), without React errors.

viser's image element renders twice per new picture: the new data, then an effect that
sets the picture's URL. At 30 pictures a second per element, on a page that is also busy
(a 3D view drawn in software, a second live image), React cannot finish the second renders
before the next picture arrives, and after 50 in a row it gives up with "Minified React
error #185" (maximum update depth exceeded): 52 of them in a user's console. A
:class:`LiveImage` is an HTML element holding an ``<img>`` with a data URL, which renders
once per picture; measured with the studio's two live images at 30 fps in headless
chromium, 0 errors where the image elements gave 5-16 in 25 s.

It has the image element's ``image`` and ``visible``, so a panel can swap one for the other.
"""

from __future__ import annotations

import base64
import html

import cv2
import numpy as np


def data_url(rgb: np.ndarray, *, format: str = "jpeg", jpeg_quality: int = 85) -> str:
    """An RGB uint8 (H, W, 3) picture as a ``data:image/...;base64,`` URL."""
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if format == "jpeg" else []
    ok, data = cv2.imencode(f".{'jpg' if format == 'jpeg' else 'png'}", bgr, params)
    if not ok:
        raise ValueError(f"could not encode a {rgb.shape} picture as {format}")
    return f"data:image/{format};base64," + base64.b64encode(data.tobytes()).decode("ascii")


class LiveImage:
    """A picture in the GUI, replaced by assigning :attr:`image` (from any thread).

    Args:
        gui: the viser GUI (inside the container it should appear in).
        image: the first picture, RGB uint8 (H, W, 3).
        label: a caption above it, as viser's image element draws one.
        format: ``jpeg`` (photos, small) or ``png`` (exact pixels, e.g. a 48x64 model image).
        jpeg_quality: 1-100.
        visible: shown at first.
    """

    def __init__(self, gui, image: np.ndarray, *, label: str | None = None, format: str = "jpeg",
                 jpeg_quality: int = 85, visible: bool = True):
        if format not in ("jpeg", "png"):
            raise ValueError(f"LiveImage format must be 'jpeg' or 'png', got {format!r}")
        self.label, self.format, self.jpeg_quality = label, format, jpeg_quality
        self._image = np.asarray(image)
        self._html = gui.add_html(self._markup(self._image), visible=visible)

    def _markup(self, rgb: np.ndarray) -> str:
        h, w = rgb.shape[:2]
        caption = ("" if self.label is None else
                   f'<div style="font-size: var(--mantine-font-size-sm)">{html.escape(self.label)}</div>')
        # width/height keep the place while a new picture decodes, so nothing below it jumps
        return (f'<div style="padding: 0 var(--mantine-spacing-xs) 0.5em">{caption}'
                f'<img alt="{html.escape(self.label or "")}" width="{w}" height="{h}" decoding="sync" '
                f'style="max-width: 100%; height: auto; display: block" '
                f'src="{data_url(rgb, format=self.format, jpeg_quality=self.jpeg_quality)}"></div>')

    @property
    def image(self) -> np.ndarray:
        """The picture on show, RGB uint8 (H, W, 3)."""
        return self._image

    @image.setter
    def image(self, rgb: np.ndarray) -> None:
        self._image = np.asarray(rgb)
        self._html.content = self._markup(self._image)

    @property
    def visible(self) -> bool:
        return bool(self._html.visible)

    @visible.setter
    def visible(self, value: bool) -> None:
        self._html.visible = bool(value)
