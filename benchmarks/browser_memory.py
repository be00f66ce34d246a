"""How much memory a browser showing the studio holds over time: the page should stay flat all day.

    python benchmarks/browser_memory.py [--minutes 10] [--rig sim:ball] [--no-goal] [--gpu]

Starts the studio in this process (a temporary workspace, a free port), opens it in Debian's
chromium (playwright, from the ``test`` extra), captures a goal (so the goal view streams too,
5 times a second; ``--no-goal`` leaves it out) and moves the stage back and forth for
``--minutes`` while the live image streams at 30 fps. Every minute it prints:

* ``renderer+gpu``: the resident memory (RSS) of chromium's renderer and GPU processes, summed;
* ``largest``: the largest of them (the page's renderer);
* ``js heap``: the page's JavaScript heap in use (CDP ``Performance.getMetrics``);
* ``decoded``: the decoded pictures the renderer keeps (its image decode cache, ``cc/image_memory``
  in a memory-infra dump): what grew when every frame was a new ``<img>``;
* ``drawn/s``: pictures the live image's canvas drew per second over the minute (``-`` on a page
  without one).

The last line is the growth from minute 2 to the end (the first minutes fill caches that
then stay). Chromium runs with ``--disable-gpu`` (WebGL drawn in software) unless ``--gpu``.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.browser_fps import stage_shuttling  # noqa: E402
from tests.browser import CHROMIUM, CHROMIUM_ARGS, VIEWPORT, decoded_images_mb, playwright_api  # noqa: E402
from tests.support import free_port  # noqa: E402

MB = 2**20
FRAMES_JS = """() => {
  const canvas = document.querySelector('canvas[aria-label="Sensor (native)"]');
  return canvas ? Number(canvas.dataset.frames || 0) : null;
}"""


def _descendants(root: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            children.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(entry))
    found, todo = [], [root]
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo += children.get(pid, [])
    return found


def chromium_memory() -> dict[str, float]:
    """RSS in MB of every chromium renderer and GPU process under this one, by ``type:pid``."""
    out = {}
    for pid in _descendants(os.getpid()):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
            rss_kb = next(int(line.split()[1]) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                          if line.startswith("VmRSS:"))
        except (OSError, StopIteration):
            continue
        kind = re.search(r"--type=([\w-]+)", cmdline)  # chromium rewrites its children's command lines
        if kind and kind.group(1) in ("renderer", "gpu-process"):
            out[f"{kind.group(1)}:{pid}"] = rss_kb / 1024
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--rig", default="sim:ball")
    ap.add_argument("--no-goal", action="store_true", help="do not capture a goal (the goal view stays still)")
    ap.add_argument("--gpu", action="store_true", help="let chromium use the GPU (default: software WebGL)")
    args = ap.parse_args()

    from tactile_studio.studio.app import Studio, StudioConfig

    chromium_args = [a for a in CHROMIUM_ARGS if not (args.gpu and a == "--disable-gpu")]
    rows: list[tuple[float, float, float]] = []  # (minute, renderer+gpu MB, largest MB)
    with tempfile.TemporaryDirectory() as ws:
        studio = Studio(StudioConfig(rig=args.rig, port=free_port(), workspace=Path(ws))).start()
        try:
            with playwright_api.sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=chromium_args)
                print(f"chromium {browser.version} ({'GPU' if args.gpu else 'software WebGL, --disable-gpu'}), "
                      f"{args.rig}, live image at {studio.config.fps:g} fps, stage moving"
                      f"{'' if args.no_goal else ', goal view on'}", flush=True)
                page = browser.new_page(viewport=VIEWPORT)
                page.set_default_timeout(120_000)
                page_cdp = page.context.new_cdp_session(page)
                page_cdp.send("Performance.enable")
                browser_cdp = browser.new_browser_cdp_session()
                page.goto(studio.url)
                page.get_by_role("button", name="STOP").wait_for()
                if not args.no_goal:
                    page.get_by_role("tab", name="Goals").click()
                    page.get_by_role("button", name="Capture goal").click()
                    while studio.state.active_goal is None:
                        time.sleep(0.1)

                with stage_shuttling(studio):
                    print(f"{'min':>4} {'renderer+gpu':>13} {'largest':>9} {'js heap':>8} {'decoded':>8} "
                          f"{'drawn/s':>8} {'load':>5}", flush=True)
                    t0 = time.monotonic()
                    drawn_before = page.evaluate(FRAMES_JS)
                    for minute in range(1, int(round(args.minutes)) + 1):
                        time.sleep(max(0.0, t0 + 60 * minute - time.monotonic()))
                        memory = chromium_memory()
                        heap = {m["name"]: m["value"] for m in page_cdp.send("Performance.getMetrics")["metrics"]}
                        drawn = page.evaluate(FRAMES_JS)
                        rate = "-" if drawn is None or drawn_before is None else f"{(drawn - drawn_before) / 60:.1f}"
                        drawn_before = drawn
                        largest = max(memory, key=memory.get)
                        rows.append((minute, sum(memory.values()), memory[largest]))
                        print(f"{minute:4d} {rows[-1][1]:10.0f} MB {rows[-1][2]:6.0f} MB {heap['JSHeapUsedSize'] / MB:5.0f} MB "
                              f"{decoded_images_mb(browser_cdp):5.0f} MB {rate:>8} {os.getloadavg()[0]:5.1f}", flush=True)
                browser.close()
        finally:
            studio.close()
    start = rows[1] if len(rows) > 1 else rows[0]
    end = rows[-1]
    span = max(1.0, end[0] - start[0])
    print(f"growth from minute {start[0]:g} to {end[0]:g}: renderer+gpu {end[1] - start[1]:+.0f} MB "
          f"({(end[1] - start[1]) / span:+.1f} MB/min), largest {end[2] - start[2]:+.0f} MB")


if __name__ == "__main__":
    main()
