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


def studio_page(context, url: str, timeout_ms: int, ready_button: str = "STOP"):
    """The context's first page on the studio at ``url``, once its ``ready_button`` is drawn."""
    page = context.pages[0] if context.pages else context.new_page()
    page.set_default_timeout(timeout_ms)
    page.goto(url)
    page.get_by_role("button", name=ready_button).wait_for()
    return page
