"""What the studio's browser tests share: Debian's chromium driven by playwright.

Importing this module skips the importing test module where playwright or chromium is
missing (``pip install -e ".[test]"`` and ``apt-get install chromium`` provide them).
"""

from __future__ import annotations

import contextlib
import shutil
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


def upload_goal(page, path: Path) -> None:
    """Upload the image at ``path`` through the Goals tab's "Upload goal image" button."""
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name="Upload goal image").click()
    chooser.value.set_files(str(path))
