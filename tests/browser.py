"""What the studio's browser tests share: Debian's chromium driven by playwright.

Importing this module skips the importing test module where playwright or chromium is
missing (``pip install -e ".[test]"`` and ``apt-get install chromium`` provide them).
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from pathlib import Path

import pytest

playwright_api = pytest.importorskip("playwright.sync_api")
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
if not Path(CHROMIUM).exists():
    pytest.skip("Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True)

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORT = {"width": 1400, "height": 900}


@contextlib.contextmanager
def chromium_context(profile_dir: Path, extra_args: tuple[str, ...] = ()):
    """A headless chromium with its own profile (a persistent context: one window, many pages)."""
    with playwright_api.sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(profile_dir), executable_path=CHROMIUM, headless=True, args=[*CHROMIUM_ARGS, *extra_args],
            viewport=VIEWPORT)
        try:
            yield context
        finally:
            context.close()


@contextlib.contextmanager
def studio_in_browser(url: str, profile_dir: Path, timeout_ms: int, ready_button: str = "STOP"):
    """A page on the studio at ``url`` in a fresh chromium (:func:`studio_page`), with playwright's
    assertions waiting ``timeout_ms`` (their default is 5 s) until the context closes."""
    playwright_api.expect.set_options(timeout=timeout_ms)
    try:
        with chromium_context(profile_dir) as context:
            yield studio_page(context, url, timeout_ms, ready_button=ready_button)
    finally:
        playwright_api.expect.set_options(timeout=None)


def studio_page(context, url: str, timeout_ms: int, ready_button: str = "STOP"):
    """The context's first page on the studio at ``url``, once its ``ready_button`` is drawn."""
    page = context.pages[0] if context.pages else context.new_page()
    page.set_default_timeout(timeout_ms)
    page.goto(url)
    page.get_by_role("button", name=ready_button).wait_for()
    return page


def live_picture(page, label: str):
    """The canvas a :class:`~tactile_studio.studio.liveimage.LiveImage` draws ``label``'s pictures on."""
    return page.get_by_role("img", name=label, exact=True)


def pictures_drawn(picture) -> int:
    """How many pictures a LiveImage's canvas (:func:`live_picture`) has drawn."""
    return int(picture.get_attribute("data-frames") or 0)


def wait_for_a_new_picture(picture, timeout_ms: float) -> None:
    """Until the canvas (:func:`live_picture`) draws another picture."""
    picture.wait_for(timeout=timeout_ms)
    before = pictures_drawn(picture)
    picture.page.wait_for_function("([el, n]) => Number(el.dataset.frames || 0) > n",
                                   arg=[picture.element_handle(), before], timeout=timeout_ms)


def upload_goal(page, path: Path) -> None:
    """Upload the image at ``path`` through the Goals tab's "Upload goal image" button."""
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name="Upload goal image").click()
    chooser.value.set_files(str(path))


def decoded_images_mb(session) -> float:
    """MB of decoded pictures the renderers keep (their image decode caches, ``cc/image_memory``),
    from one memory-infra dump; ``session`` is a browser CDP session (``browser.new_browser_cdp_session()``)."""
    done: dict = {}
    session.once("Tracing.tracingComplete", done.update)
    session.send("Tracing.start", {"traceConfig": {"includedCategories": ["disabled-by-default-memory-infra"],
                                                   "memoryDumpConfig": {"triggers": []}},
                                   "transferMode": "ReturnAsStream"})
    session.send("Tracing.requestMemoryDump", {"deterministic": True, "levelOfDetail": "detailed"})
    session.send("Tracing.end")
    deadline = time.monotonic() + 60
    while "stream" not in done and time.monotonic() < deadline:
        session.send("Browser.getVersion")  # lets playwright deliver the event
        time.sleep(0.2)
    if "stream" not in done:
        raise RuntimeError("chromium sent no memory dump within 60 s")
    chunks, eof = [], False
    while not eof:
        chunk = session.send("IO.read", {"handle": done["stream"], "size": 1 << 20})
        chunks.append(chunk["data"])
        eof = chunk.get("eof", False)
    session.send("IO.close", {"handle": done["stream"]})
    trace = json.loads("".join(chunks))
    total = 0.0
    for event in trace["traceEvents"] if isinstance(trace, dict) else trace:
        if event.get("ph") == "v":
            size = event["args"]["dumps"].get("allocators", {}).get("cc/image_memory", {}).get("attrs", {}).get("size")
            total += int(size["value"], 16) / 2**20 if size else 0.0
    return total
