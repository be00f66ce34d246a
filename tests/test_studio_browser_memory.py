"""A page left open all day keeps its memory: streamed live pictures must not pile up, decoded, in chromium.

Every new ``<img>`` picture the page paints stays decoded in the renderer's image decode cache
(chromium's ``cc/image_memory``; it lets go at 1000 pictures or under memory pressure): the
studio's tab held 199 MB of decoded live frames after 7 minutes and grew on. A viser server with
one :class:`~tactile_studio.studio.liveimage.LiveImage` streams pictures to a headless chromium,
and a memory-infra dump says what the renderer keeps. ``benchmarks/browser_memory.py`` watches a
whole studio for minutes.
"""

from __future__ import annotations

import base64
import time

import cv2
import numpy as np
import pytest

from tactile_studio.studio.liveimage import LiveImage
from tests.browser import chromium_context, decoded_images_mb  # skips this module without a browser
from tests.support import free_port

FRAMES = 150  # at 30 fps: 5 s
SIZE = (240, 320)  # the simulated sensor's: 0.29 MB a picture decoded (4 bytes a pixel)
MAX_DECODED_MB = 10.0  # 34 pictures' worth; with an <img> per picture it held 40-45 MB
WAIT_MS = 30_000
SHOWN_JS = """el => el.tagName === "CANVAS" ? el.toDataURL("image/png") : el.src"""

def picture(i: int) -> np.ndarray:
    """A different RGB uint8 (240, 320, 3) picture for each ``i``: a gradient and a square that moves."""
    h, w = SIZE
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    img[..., 1] = (i * 7) % 256
    x = (i * 9) % (w - 40)
    img[100:140, x:x + 40] = (255, 255, 255)
    return img

@pytest.fixture
def server():
    import viser

    s = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield s
    s.stop()

def test_streamed_live_pictures_are_not_kept_decoded(server, tmp_path):
    live = LiveImage(server.gui, picture(0), label="Live picture")
    with chromium_context(tmp_path / "chromium-profile") as context:
        page = context.pages[0] if context.pages else context.new_page()
        page.set_default_timeout(WAIT_MS)
        page.goto(f"http://127.0.0.1:{server.get_port()}")
        shown = page.get_by_role("img", name="Live picture", exact=True)  # a canvas now, an <img> before
        shown.wait_for()
        session = context.browser.new_browser_cdp_session()
        before_mb = decoded_images_mb(session)
        t0 = time.monotonic()
        for i in range(1, FRAMES + 1):
            live.image = picture(i)
            time.sleep(max(0.0, t0 + i / 30 - time.monotonic()))
        # the last picture is on show (JPEG: close, not equal)
        last = picture(FRAMES)

        def showing_last() -> bool:
            data = base64.b64decode(shown.evaluate(SHOWN_JS).split(",", 1)[1])
            rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            return rgb.shape == last.shape and float(np.abs(rgb.astype(int) - last).mean()) < 6

        deadline = time.monotonic() + WAIT_MS / 1000
        while not showing_last():
            assert time.monotonic() < deadline, "the page never showed the last picture"
            time.sleep(0.2)
        kept_mb = decoded_images_mb(session) - before_mb
        assert kept_mb < MAX_DECODED_MB, (
            f"after {FRAMES} pictures of {SIZE[1]}x{SIZE[0]} the renderer keeps {kept_mb:.0f} MB of them decoded")
