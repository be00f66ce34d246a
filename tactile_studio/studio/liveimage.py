"""A GUI picture that changes many times a second (the live sensor frames, the goal view):
drawn on one ``<canvas>``, so that a page left open all day keeps its memory flat.

Two things went wrong with the obvious ways to show a changing picture:

* viser's image element renders twice per new picture; at 30 pictures a second on a busy
  page React gave up with "Minified React error #185" (maximum update depth exceeded).
  An HTML element renders once per picture.
* Every new ``<img>`` picture, whatever its URL (data or blob), is decoded once it is painted
  and kept, decoded, in the renderer's image decode cache (Chromium's cc cache, which drops
  old pictures only at 1000 of them or under memory pressure). Measured with memory-infra
  dumps in headless chromium: the studio's tab held 199 MB of decoded frames after 7 minutes
  (1000 frames of 320x240 and 192x144, 4 bytes a pixel) and the goal view's pictures are
  1 MB each. A canvas holds one bitmap: the picture is decoded with ``createImageBitmap``,
  drawn, and the bitmap closed.

So a :class:`LiveImage` is two HTML elements: a still one with the caption and the canvas,
and a hidden carrier whose content is replaced with each picture (a data URL in an attribute:
no image is made from it). One small page script (``LIVE_JS``, carried like the keyboard
script in ``jog.py`` by an ``<img>`` whose load fails) watches for carriers, decodes the
newest picture of each (three decodes at a time per canvas; a picture that arrives meanwhile
replaces the waiting one, and a late one is never drawn over a newer one) and draws it; the
canvas counts what it drew in ``data-frames`` (and pictures that did not decode in ``data-errors``).
With ``enlarge=True`` a click shows the picture large over the page, live (click or Esc closes).

It has the image element's ``image`` and ``visible``, so a panel can swap one for the other.
"""

from __future__ import annotations

import base64
import html
import itertools

import cv2
import numpy as np

_ids = itertools.count()

LIVE_JS = """
(() => {
  if (window.__tactileLiveImages) return;
  window.__tactileLiveImages = true;
  const IN_FLIGHT = 3;  // decodes per canvas at a time: one picture decodes in 50-500 ms on a busy page
  const jobs = new Map();  // canvas id -> {next: the newest picture not yet decoding, busy, seq, shown}
  const enlarged = new Map();  // canvas id -> the canvas of its enlarged view
  // The picture's bytes, decoded here (fetch(src) took seconds on a busy page), then decoded to a
  // bitmap off the main thread. Not ImageDecoder: a VideoFrame drawn on a canvas stays decoded in
  // the renderer's cache like an <img> does.
  const decode = (src) => {
    const text = atob(src.slice(src.indexOf(",") + 1));
    const bytes = new Uint8Array(text.length);
    for (let i = 0; i < text.length; i++) bytes[i] = text.charCodeAt(i);
    return createImageBitmap(new Blob([bytes], {type: src.slice(5, src.indexOf(";"))}));
  };
  const draw = (canvas, picture) => {
    if (canvas.width !== picture.width || canvas.height !== picture.height) {
      canvas.width = picture.width; canvas.height = picture.height;
    }
    canvas.getContext("2d").drawImage(picture, 0, 0);
  };
  const count = (id, what) => {
    const canvas = document.getElementById(id);
    if (canvas) canvas.dataset[what] = String(Number(canvas.dataset[what] || 0) + 1);
  };
  const pump = (id, job) => {
    while (job.next && job.busy < IN_FLIGHT) {
      const src = job.next, seq = ++job.seq;
      job.next = null;
      job.busy++;
      decode(src).then((picture) => {
        if (seq > job.shown) {  // an older picture that finished late is not drawn over a newer one
          job.shown = seq;
          const canvas = document.getElementById(id);
          if (canvas) draw(canvas, picture);
          if (enlarged.has(id)) draw(enlarged.get(id), picture);
          count(id, "frames");
        }
        picture.close();
      }).catch(() => count(id, "errors")).finally(() => { job.busy--; pump(id, job); });
    }
  };
  const show = (carrier) => {
    const id = carrier.dataset.liveFor;
    if (!jobs.has(id)) jobs.set(id, {next: null, busy: 0, seq: 0, shown: 0});
    const job = jobs.get(id);
    job.next = carrier.dataset.src;
    pump(id, job);
  };
  const scan = (node) => {
    if (node.nodeType !== 1) return;
    const all = (sel) => (node.matches(sel) ? [node] : []).concat([...node.querySelectorAll(sel)]);
    all("[data-live-for]").forEach(show);
    for (const canvas of all("canvas[data-live]")) {  // mounted again (shown after hidden): its last picture
      const carrier = document.querySelector(`[data-live-for="${canvas.id}"]`);
      if (carrier) show(carrier);
    }
  };
  new MutationObserver((records) => {
    for (const r of records) r.addedNodes.forEach(scan);
  }).observe(document.body, {childList: true, subtree: true});
  scan(document.body);
  const close = () => {
    document.querySelectorAll(".tactile-live-enlarged").forEach((el) => el.remove());
    enlarged.clear();
  };
  document.addEventListener("click", (e) => {
    const canvas = e.target.closest && e.target.closest("canvas[data-live-enlarge]");
    if (!canvas) return;
    const overlay = document.createElement("div");
    overlay.className = "tactile-live-enlarged";
    overlay.style.cssText = "position: fixed; inset: 0; z-index: 300; background: rgba(0, 0, 0, 0.7); " +
      "display: flex; align-items: center; justify-content: center; cursor: zoom-out";
    const big = document.createElement("canvas");
    big.width = canvas.width; big.height = canvas.height;
    const scale = Math.min(0.92 * innerWidth / canvas.width, 0.92 * innerHeight / canvas.height);
    big.style.width = `${Math.round(canvas.width * scale)}px`;
    big.setAttribute("role", "img");
    big.setAttribute("aria-label", `${canvas.getAttribute("aria-label")} (enlarged)`);
    big.getContext("2d").drawImage(canvas, 0, 0);
    overlay.appendChild(big);
    overlay.addEventListener("click", close);
    document.body.appendChild(overlay);
    enlarged.set(canvas.id, big);
  });
  window.addEventListener("keydown", (e) => { if (e.key === "Escape") close(); });
})();
"""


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
        label: a caption above it, as viser's image element draws one; also the canvas's
            accessible name (``aria-label``; the goal view's has no caption but is named).
        format: ``jpeg`` (photos, small) or ``png`` (exact pixels, e.g. a 48x64 model image).
        jpeg_quality: 1-100.
        visible: shown at first.
        enlarge: a click shows the picture large over the page.
        caption: draw ``label`` above the picture (False: the label only names it).
    """

    def __init__(self, gui, image: np.ndarray, *, label: str | None = None, format: str = "jpeg",
                 jpeg_quality: int = 85, visible: bool = True, enlarge: bool = False, caption: bool = True):
        if format not in ("jpeg", "png"):
            raise ValueError(f"LiveImage format must be 'jpeg' or 'png', got {format!r}")
        self.label, self.format, self.jpeg_quality = label, format, jpeg_quality
        self.canvas_id = f"tactile-live-{next(_ids)}"
        self._image = np.asarray(image)
        self._view = gui.add_html(self._view_markup(self._image.shape[:2], enlarge, caption), visible=visible)
        self._feed = gui.add_html(self._feed_markup(self._image), visible=visible)

    def _view_markup(self, size: tuple[int, int], enlarge: bool, caption: bool) -> str:
        h, w = size
        name = html.escape(self.label or "")
        text = ('' if self.label is None or not caption else
                f'<div style="font-size: var(--mantine-font-size-sm)">{name}</div>')
        zoom = ' data-live-enlarge title="click to enlarge"' if enlarge else ""
        # width/height give the canvas its place (and aspect) before the first picture is drawn
        return (f'<div style="padding: 0 var(--mantine-spacing-xs) 0.5em">{text}'
                f'<canvas id="{self.canvas_id}" data-live role="img" aria-label="{name}" width="{w}" height="{h}"'
                f'{zoom} style="max-width: 100%; height: auto; display: block{"; cursor: zoom-in" if enlarge else ""}">'
                f'</canvas><img src="data:," alt="" style="display: none" '
                f'onerror="{html.escape(LIVE_JS, quote=True)}"></div>')

    def _feed_markup(self, rgb: np.ndarray) -> str:
        src = data_url(rgb, format=self.format, jpeg_quality=self.jpeg_quality)
        return f'<div hidden data-live-for="{self.canvas_id}" data-src="{src}"></div>'

    @property
    def image(self) -> np.ndarray:
        """The picture on show, RGB uint8 (H, W, 3)."""
        return self._image

    @image.setter
    def image(self, rgb: np.ndarray) -> None:
        self._image = np.asarray(rgb)
        self._feed.content = self._feed_markup(self._image)

    @property
    def visible(self) -> bool:
        return bool(self._view.visible)

    @visible.setter
    def visible(self, value: bool) -> None:
        self._view.visible = self._feed.visible = bool(value)
