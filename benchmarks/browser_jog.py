"""Hold-to-jog from a browser with the 3D view on: distance against the expected, how soon the
stage stops after the release, and the live image's frame rate, without and with a CPU load.

    python benchmarks/browser_jog.py [--holds 5] [--hold-s 3] [--feed 300] [--load 2] [--gpu]

Starts the studio in this process (simulated ball rig, a temporary workspace, a free port, the
live view at its 30 fps), opens it in Debian's chromium (playwright, from the ``test`` extra;
``--disable-gpu`` unless ``--gpu``: WebGL drawn in software) and holds +X and -X in turn with the
mouse, ``--holds`` times without extra load and ``--holds`` times with ``--load`` busy processes
(``python -c "while True: pass"``) running for the holds. The 3D view stays on. Per hold: the
distance the stage moved against feed x (hold - 0.4 s) (a press becomes a hold after 0.4 s),
the time from letting the mouse button go to the stage standing still, and the live images the
page showed per second during the hold. Prints the medians per condition, with the machine's
1-minute load average at the end of the condition's holds.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.browser_fps import COUNT_JS  # noqa: E402
from tests.browser import CHROMIUM, VIEWPORT, playwright_api  # noqa: E402
from tests.support import cpu_load, free_port, wait_until  # noqa: E402

HOLD_START_S = 0.4  # tactile_studio.studio.jog.HOLD_START_S
X_EDGES_MM = (-12.0, 12.0)  # holds shuttle between these (the travel box is -14..14)
FRAMES_BETWEEN_JS = """([t0, t1]) => window.__frames.filter(
  (t) => performance.timeOrigin + t >= t0 && performance.timeOrigin + t < t1).length"""


def x_mm(studio) -> float:
    return float(studio.state.rig.stage.position_mm[0])


def one_hold(studio, page, label: str, hold_s: float, feed_mm_min: float) -> dict:
    """Hold ``label`` for ``hold_s``; the distance, the expected one, the stop latency and the live fps."""
    samples: list[tuple[float, float]] = []
    done = threading.Event()

    def trace():
        while not done.is_set():
            samples.append((time.monotonic(), x_mm(studio)))
            time.sleep(0.005)

    box = page.get_by_role("button", name=label, exact=True).bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    x0 = x_mm(studio)
    tracer = threading.Thread(target=trace, daemon=True)
    tracer.start()
    t_down, wall_down = time.monotonic(), time.time() * 1000
    page.mouse.down()
    time.sleep(max(0.0, hold_s - (time.monotonic() - t_down)))
    t_up, wall_up = time.monotonic(), time.time() * 1000
    page.mouse.up()
    wait_until(studio.state.motion_idle, 30, "the jog to end")
    time.sleep(0.3)
    done.set()
    tracer.join()
    final = samples[-1][1]
    moving = [t for t, x in samples if abs(x - final) > 1e-3]
    frames = page.evaluate(FRAMES_BETWEEN_JS, [wall_down + 500, wall_up])
    return {"moved_mm": abs(final - x0), "expected_mm": feed_mm_min / 60.0 * (t_up - t_down - HOLD_START_S),
            "stop_s": (moving[-1] if moving else t_up) - t_up, "fps": frames / max(1e-3, (wall_up - wall_down - 500) / 1000)}


def condition(studio, page, holds: int, hold_s: float, feed_mm_min: float) -> tuple[list[dict], float]:
    results = []
    for _ in range(holds):
        label = "+X" if x_mm(studio) < 0 else "-X"
        results.append(one_hold(studio, page, label, hold_s, feed_mm_min))
        time.sleep(0.5)
    return results, os.getloadavg()[0]


def line(name: str, results: list[dict], load_avg: float) -> str:
    med = {k: statistics.median(r[k] for r in results) for k in results[0]}
    ratio = statistics.median(r["moved_mm"] / r["expected_mm"] for r in results)
    worst_stop = max(r["stop_s"] for r in results)
    when = (f"{med['stop_s']:.2f} s after the release (worst {worst_stop:.2f} s)" if med["stop_s"] >= 0 else
            f"{-med['stop_s']:.2f} s before the release (the deadman)")
    return (f"  {name:22s} (load avg {load_avg:4.1f}): moved {med['moved_mm']:5.2f} mm of {med['expected_mm']:5.2f} "
            f"expected ({100 * ratio:3.0f} %), stopped {when}, live image {med['fps']:4.1f} fps")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--holds", type=int, default=5, help="holds per condition")
    ap.add_argument("--hold-s", type=float, default=3.0)
    ap.add_argument("--feed", type=float, default=300.0, help="mm/min (300: 5 mm/s)")
    ap.add_argument("--load", type=int, default=2, help="busy processes in the loaded condition")
    ap.add_argument("--gpu", action="store_true", help="let chromium use the GPU (default: software WebGL)")
    args = ap.parse_args()
    if args.feed / 60.0 * (args.hold_s - HOLD_START_S) > X_EDGES_MM[1] - X_EDGES_MM[0] - 1.0:
        ap.error("a hold that long at that feed would run into the travel box's edge")

    from tactile_studio.studio.app import Studio, StudioConfig

    chromium_args = ["--headless", "--no-sandbox", "--no-first-run", "--disable-background-networking"]
    if not args.gpu:
        chromium_args.append("--disable-gpu")
    with tempfile.TemporaryDirectory() as ws:
        studio = Studio(StudioConfig(rig="sim:ball", port=free_port(), workspace=Path(ws))).start()
        try:
            jog = studio.panels["jog"]
            jog.feed.value = args.feed
            studio.state.post_move_to((X_EDGES_MM[0], 0.0, 8.5))
            with playwright_api.sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=chromium_args)
                page = browser.new_page(viewport=VIEWPORT)
                page.set_default_timeout(180_000)
                page.goto(studio.url)
                page.get_by_role("button", name="+X", exact=True).wait_for()
                page.wait_for_function(COUNT_JS)
                wired = getattr(jog, "wire", None)  # the jog wire (studio/jogwire.py), where the code has one
                if wired is not None:
                    wait_until(lambda: any(wired.carries(c) for c in studio.server.get_clients()), 180,
                               "the page's jog wire")
                time.sleep(5.0)  # the first scene drawn, the page settled
                quiet = condition(studio, page, args.holds, args.hold_s, args.feed)
                with cpu_load(args.load):
                    loaded = condition(studio, page, args.holds, args.hold_s, args.feed)
                browser.close()
        finally:
            studio.close()
    print(f"hold-to-jog in chromium ({'GPU' if args.gpu else 'software WebGL, --disable-gpu'}), sim:ball, 3D view "
          f"on, live view {studio.config.fps:g} fps; {args.holds} holds of {args.hold_s:g} s of +-X at "
          f"{args.feed:g} mm/min per condition, medians ({os.cpu_count()} CPU cores):")
    print(line("no extra load", *quiet))
    print(line(f"{args.load} busy processes", *loaded))


if __name__ == "__main__":
    main()
