"""The studio starts on every simulated rig and its page stays free of errors (issue 12).

Each rig is started as a user starts it, ``tactile-studio --rig sim:X``, and opened in
Debian's chromium (playwright): the live image must update and the browser's 3D scene must
hold the task's object. A session on the ball (jog, capture a goal, a short run) must leave
the browser console without errors, and "Pause 3D view" must hide the scene while the live
image goes on. Screenshots: ``/tmp/startup_<task>.png``, ``/tmp/startup_paused.png``.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tactile_studio.studio.app import Studio, StudioConfig  # noqa: E402
from tests.browser import (  # skips this module without a browser
    CHROMIUM,
    CHROMIUM_ARGS,
    VIEWPORT,
    live_picture,
    playwright_api,
    wait_for_a_new_picture,
)
from tests.support import free_port  # noqa: E402

WAIT_MS = 60_000  # this machine's two cores are shared: a software-drawn 3D view makes the page slow
OBJECT_NODE = {"ball": "/object/ball", "stick": "/object/cap", "die": "/object/die"}
SCENE_NODE_JS = "name => { const t = window.__viserSceneTree; const n = t && t.getState()[name]; " \
                "return n ? {type: n.message.type, visible: n.effectiveVisibility !== false} : null; }"
XCAR_X_JS = "() => window.__viserMutable.nodeRefFromName['/gantry/xcar']?.position.x"  # the drawn x, scene cm


@pytest.fixture(scope="module")
def browser():
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


class Console:
    """Uncaught page errors and console errors of one page (React's #185 arrives as a page error)."""

    def __init__(self, page):
        self.errors: list[str] = []
        page.on("pageerror", lambda exc: self.errors.append(f"pageerror: {exc}"))
        page.on("console", lambda msg: self.errors.append(f"console.error: {msg.text}") if msg.type == "error"
                else None)


@contextlib.contextmanager
def open_page(browser, url: str):
    page = browser.new_page(viewport=VIEWPORT)
    page.set_default_timeout(WAIT_MS)
    console = Console(page)
    try:
        page.goto(url)
        yield page, console
    finally:
        page.close()


def wait_for_live_updates(page) -> None:
    wait_for_a_new_picture(live_picture(page, "Sensor (native)"), WAIT_MS)


def scene_node(page, name: str):
    return page.evaluate(SCENE_NODE_JS, name)


@contextlib.contextmanager
def studio_command(rig: str, workspace: Path):
    """``tactile-studio --rig RIG`` in a subprocess, on a free port; yields its URL; Ctrl-C at the end."""
    port = free_port()
    env = dict(os.environ, MUJOCO_GL="disable", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "tactile_studio.cli", "--rig", rig, "--port", str(port),
                             "--workspace", str(workspace)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env)
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 120
        while not any("open http" in line for line in lines):
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                raise AssertionError(f"`tactile-studio --rig {rig}` exited with {proc.returncode}:\n" + "".join(lines))
            lines.append(line)
            assert time.monotonic() < deadline, "the studio did not announce its URL:\n" + "".join(lines)
        yield f"http://127.0.0.1:{port}"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        lines.append(out)
    text = "".join(lines)
    assert proc.returncode == 0 and "Traceback" not in text, text


@pytest.mark.parametrize("rig", ["sim:ball", "sim:stick", "sim:die", "sim:die:plate"])
def test_the_studio_command_serves_a_working_page_on_every_rig(browser, tmp_path, rig):
    task = rig.split(":")[1]
    with studio_command(rig, tmp_path / "recordings") as url, open_page(browser, url) as (page, _):
        page.get_by_role("button", name="STOP").wait_for()
        wait_for_live_updates(page)
        node = page.wait_for_function(SCENE_NODE_JS, arg=OBJECT_NODE[task], timeout=WAIT_MS).json_value()
        assert node["visible"], node
        if task == "die":
            assert node["type"] == "MeshMessage"  # the icosahedron, sent as vertices and faces
        drawn = page.wait_for_function("() => { const i = window.__viserTestpoints?.rendererInfo; "
                                       "return i && i.render.triangles > 0 ? i.render.triangles : 0; }",
                                       timeout=WAIT_MS).json_value()
        assert drawn > 0
        page.wait_for_timeout(1000)  # a frame of the scene for the picture
        page.screenshot(path=f"/tmp/startup_{rig.replace(':', '_')}.png")


@pytest.fixture(scope="module")
def ball_studio(tmp_path_factory):
    s = Studio(StudioConfig(rig="sim:ball", port=free_port(), workspace=tmp_path_factory.mktemp("ws"))).start()
    yield s
    s.close()


def _set_number(page, label: str, value) -> None:
    box = page.get_by_label(label, exact=True)
    box.fill(str(value))
    box.press("Enter")


def test_a_session_leaves_the_console_without_errors(browser, ball_studio):
    studio = ball_studio
    with open_page(browser, studio.url) as (page, console):
        page.get_by_role("button", name="STOP").wait_for()
        wait_for_live_updates(page)
        # jog: down into the ball (its top is at z = 7 mm; the start is 8.5), and sideways
        for label in ("-Z", "-Z", "+X"):
            page.get_by_role("button", name=label, exact=True).click()
            page.wait_for_timeout(300)
            deadline = time.monotonic() + 60
            while not studio.state.motion_idle() and time.monotonic() < deadline:
                page.wait_for_timeout(100)
        page.get_by_role("tab", name="Goals").click()
        page.get_by_role("button", name="Capture goal").click()
        deadline = time.monotonic() + 60
        while studio.state.active_goal is None and time.monotonic() < deadline:
            page.wait_for_timeout(100)
        assert studio.state.active_goal is not None
        # a short job: the centroid baseline, 3 steps; the run folder names the goal it heads for
        page.get_by_role("tab", name="Jobs").click()
        playwright_api.expect(page.locator("p", has_text="(the active goal;").first).to_contain_text(
            studio.state.active_goal, timeout=WAIT_MS)
        _set_number(page, "Control steps", 3)
        page.get_by_role("button", name="Centroid baseline").click()
        playwright_api.expect(page.locator("p", has_text="Job:").first).to_contain_text("done", timeout=120_000)
        page.wait_for_timeout(2000)  # the last updates of the run reach the page
        assert not console.errors, f"{len(console.errors)} errors, first: {console.errors[:3]}"


def test_pause_3d_view_hides_the_scene_and_the_live_image_goes_on(browser, ball_studio):
    studio = ball_studio
    stage = studio.panels["stage3d"]
    with open_page(browser, studio.url) as (page, _):
        page.get_by_role("button", name="STOP").wait_for()
        page.wait_for_function(SCENE_NODE_JS, arg="/gantry", timeout=WAIT_MS)
        page.get_by_label("Pause 3D view").check()
        page.wait_for_function(f"() => ({SCENE_NODE_JS})('/gantry')?.visible === false", timeout=WAIT_MS)
        assert stage.paused and not scene_node(page, OBJECT_NODE["ball"])["visible"]
        # paused, a move is not sent to the scene, but the live view and the readout follow it
        studio.state.post_move_to([-2.0, 0.0, 9.0])
        playwright_api.expect(page.locator("p", has_text="Position:").first).to_contain_text(
            re.compile(r"x -2\.000"), timeout=WAIT_MS)
        wait_for_live_updates(page)
        assert page.evaluate(XCAR_X_JS) != pytest.approx(-0.2, abs=1e-3)  # the scene still shows the old place
        playwright_api.expect(page.get_by_text("The 3D stage is hidden")).to_be_visible(timeout=WAIT_MS)
        page.screenshot(path="/tmp/startup_paused.png")
        page.get_by_role("button", name="Show the 3D view").click()  # the note's button resumes it too
        playwright_api.expect(page.get_by_label("Pause 3D view")).not_to_be_checked(timeout=WAIT_MS)
        page.wait_for_function(f"() => ({SCENE_NODE_JS})('/gantry')?.visible === true", timeout=WAIT_MS)
        page.wait_for_function(f"() => Math.abs(({XCAR_X_JS})() + 0.2) < 1e-3", timeout=WAIT_MS)  # x = -2 mm
