"""How many live sensor frames per second a browser shows, with the 3D view idle, moving and paused.

    python benchmarks/browser_fps.py [--seconds 10] [--rig sim:ball] [--gpu]

Starts the studio in this process (a temporary workspace, a free port), opens it in Debian's
chromium (playwright, from the ``test`` extra) and counts, in the page, how often the live
image's canvas draws a new picture. Three phases, each ``--seconds`` long: the stage still; the stage
moving back and forth (every move redraws the 3D scene); "Pause 3D view" on while it moves.
Chromium runs with ``--disable-gpu`` (WebGL drawn in software, like a remote desktop without
a GPU) unless ``--gpu`` is given. Prints one line per phase with the median of 1 s windows.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.browser import CHROMIUM, VIEWPORT, playwright_api  # noqa: E402
from tests.support import free_port  # noqa: E402

COUNT_JS = """() => {
  // the live image is a canvas (studio/liveimage.py) that counts the pictures it drew in data-frames
  const canvas = document.querySelector('canvas[aria-label="Sensor (native)"]');
  if (!canvas) return false;
  window.__frames = [];
  new MutationObserver(() => window.__frames.push(performance.now()))
    .observe(canvas, {attributes: true, attributeFilter: ["data-frames"]});
  return true;
}"""
WINDOWS_JS = """([t0, t1]) => {
  const f = window.__frames.filter(t => t >= t0 && t < t1);
  const out = [];
  for (let s = t0; s + 1000 <= t1; s += 1000) out.push(f.filter(t => t >= s && t < s + 1000).length);
  return out;
}"""


@contextlib.contextmanager
def stage_shuttling(studio):
    """The studio's stage moving back and forth between x = -2 and 2 mm for the block (a thread)."""
    moving = threading.Event()

    def shuttle():
        x = 2.0
        while moving.is_set():
            studio.state.post_move_to((x, 0.0, 8.0))
            while moving.is_set() and not studio.state.motion_idle():
                time.sleep(0.02)
            x = -x

    moving.set()
    worker = threading.Thread(target=shuttle, daemon=True)
    worker.start()
    try:
        yield
    finally:
        moving.clear()
        worker.join(10)


def phase(page, seconds: float) -> float:
    t0 = page.evaluate("performance.now()")
    time.sleep(seconds)
    t1 = page.evaluate("performance.now()")
    return statistics.median(page.evaluate(WINDOWS_JS, [t0, t1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rig", default="sim:ball")
    ap.add_argument("--gpu", action="store_true", help="let chromium use the GPU (default: software WebGL)")
    args = ap.parse_args()

    from tactile_studio.studio.app import Studio, StudioConfig

    chromium_args = ["--headless", "--no-sandbox", "--no-first-run", "--disable-background-networking"]
    if not args.gpu:
        chromium_args.append("--disable-gpu")
    with tempfile.TemporaryDirectory() as ws:
        studio = Studio(StudioConfig(rig=args.rig, port=free_port(), workspace=Path(ws))).start()
        try:
            with playwright_api.sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=chromium_args)
                page = browser.new_page(viewport=VIEWPORT)
                page.set_default_timeout(120_000)
                page.goto(studio.url)
                page.get_by_role("button", name="STOP").wait_for()
                page.wait_for_function(COUNT_JS)
                time.sleep(2.0)  # the first frames and the scene settle
                results = {"3D view on, stage still": phase(page, args.seconds)}

                with stage_shuttling(studio):
                    results["3D view on, stage moving"] = phase(page, args.seconds)
                    page.get_by_label("Pause 3D view").check()
                    time.sleep(1.0)
                    results["3D view paused, stage moving"] = phase(page, args.seconds)
                browser.close()
        finally:
            studio.close()
    server_fps = studio.config.fps
    print(f"live image in chromium ({'GPU' if args.gpu else 'software WebGL, --disable-gpu'}), "
          f"{args.rig}, server sends {server_fps:g} fps; median of 1 s windows over {args.seconds:g} s:")
    for name, fps in results.items():
        print(f"  {name:30s} {fps:5.1f} fps")


if __name__ == "__main__":
    main()
