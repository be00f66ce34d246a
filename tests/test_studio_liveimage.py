"""The studio's pictures that change every frame (studio/liveimage.py, studio/live.py), without a browser.

A browser keeps every ``<img>`` picture it painted in its decode cache (the studio's tab held
199 MB of decoded live frames after 7 minutes, and the goal view's are 1 MB each), so a picture
that changes every frame must never reach the page as a new ``<img>``, nor through viser's image
element (a new ``<img>`` picture per update too). tests/test_studio_browser_memory.py measures it
in chromium.
"""

from __future__ import annotations

import base64
import contextlib
import re

import cv2
import numpy as np

from tactile_studio.control.goals import GoalStore
from tactile_studio.studio.live import GOAL_VIEW_EVERY, LivePanel
from tactile_studio.studio.liveimage import LIVE_JS, LiveImage
from tactile_studio.studio.state import Sample

IMG_WITH_PICTURE = re.compile(r"<img[^>]*\ssrc=\"data:image/")


class Element:
    """A GUI element that records every picture or content it is given after it was made."""

    def __init__(self, kind: str, **fields):
        self.kind, self.visible = kind, True
        self.__dict__.update(fields)
        self.updates: list[tuple[str, object]] = []

    def __setattr__(self, name, value):
        if name in ("content", "image") and "updates" in self.__dict__:
            self.updates.append((name, value))
        object.__setattr__(self, name, value)

    @contextlib.contextmanager
    def add_tab(self, *args, **kwargs):  # a panel's tab
        yield self

    def float(self, **kwargs) -> None:
        pass


class Gui:
    def __init__(self):
        self.elements: list[Element] = []

    def _add(self, kind: str, **fields) -> Element:
        self.elements.append(Element(kind, **fields))
        return self.elements[-1]

    def add_html(self, content, *, visible=True):
        return self._add("html", content=content, visible=visible)

    def add_image(self, image, **kwargs):
        return self._add("image", image=image)

    def add_markdown(self, content, **kwargs):
        return self._add("markdown", content=content)

    def add_checkbox(self, label, value, **kwargs):
        return self._add("checkbox", value=value)

    def add_panel(self, *, visible=True):
        return self._add("panel", visible=visible)


class State:
    """What LivePanel.follow_goals reads of the studio's state."""

    def __init__(self, goals_dir, active_goal):
        self.rig, self.goals_dir, self.active_goal = None, goals_dir, active_goal

    def on(self, topic, fn) -> None:
        pass


def test_the_live_panel_never_sends_a_frame_as_an_img(tmp_path):
    rng = np.random.default_rng(0)
    background = np.full((240, 320, 3), 90, np.uint8)
    goal = GoalStore(tmp_path).save(background, name="g")
    gui = Gui()
    panel = LivePanel(gui, (240, 320), state=State(tmp_path, goal.name))
    for _ in range(2 * GOAL_VIEW_EVERY):  # the goal view draws every GOAL_VIEW_EVERY-th frame: twice
        frame = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
        panel.update(Sample(frame=frame, background=background, position_mm=np.zeros(3), stage_state="idle",
                            force_n=0.1))
    moving = [e for e in gui.elements if e.kind != "markdown" and len(e.updates) >= 2]  # not the text lines
    assert len(moving) == 3, [e.kind for e in moving]  # the native frame, the model image, the goal view
    assert not [e for e in moving if e.kind == "image"], "a picture that changes every frame through gui.add_image"
    for element in moving:
        for _, content in element.updates:
            assert not IMG_WITH_PICTURE.search(content), f"a new <img> picture every frame: {content[:120]}"


def test_a_live_image_is_a_still_canvas_and_a_hidden_carrier_of_the_picture():
    gui = Gui()
    live = LiveImage(gui, np.zeros((240, 320, 3), np.uint8), label="Sensor <native>", format="png")
    view, feed = gui.elements
    picture = np.zeros((240, 320, 3), np.uint8)
    picture[:, :160] = (255, 0, 0)
    live.image = picture
    assert view.updates == [] and len(feed.updates) == 1  # the canvas's element is never sent again
    assert "Sensor &lt;native&gt;" in view.content and f'<canvas id="{live.canvas_id}"' in view.content
    assert 'aria-label="Sensor &lt;native&gt;"' in view.content and 'width="320" height="240"' in view.content
    assert 'onerror="' in view.content  # the page script (LIVE_JS) that draws the pictures
    markup = feed.content
    assert markup.startswith(f'<div hidden data-live-for="{live.canvas_id}"') and "<img" not in markup
    data = base64.b64decode(re.search(r'data-src="data:image/png;base64,([^"]+)"', markup).group(1))
    decoded = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.array_equal(decoded, picture) and live.image is picture
    live.visible = False
    assert view.visible is False and feed.visible is False and not live.visible


def test_the_page_script_only_decodes_and_draws():
    view = LiveImage(Gui(), np.zeros((8, 8, 3), np.uint8), label='a "label"')._view.content
    script = view.split('onerror="')[1].split('"')[0]
    assert view.count("onerror=") == 1 and "<script" not in view and "&quot;" in script  # escaped into the attribute
    for call in ("innerHTML", "insertAdjacentHTML", "eval(", "Function(", "fetch(", "outerHTML"):
        assert call not in LIVE_JS.replace("fetch(src) took", ""), call  # it inserts no markup and loads nothing
    assert "createImageBitmap" in LIVE_JS and "drawImage" in LIVE_JS
