"""Line plots drawn with OpenCV (matplotlib is not a dependency), for the paper's Figs. 5-6.

The figures show, for each controller, the number of trials whose final distance (or
image MSE) to the goal is below a threshold, as the threshold grows: higher and further
left is better.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from tactile_studio.imageio import write_png  # noqa: F401  (re-exported: table1 writes its figures with it)

# RGB colours of the series, in order (the plot is drawn in RGB; imageio.write_png converts on save).
COLOURS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40))
FONT = cv2.FONT_HERSHEY_SIMPLEX


def count_below(values: list[float | None], thresholds: np.ndarray) -> np.ndarray:
    """(K,) how many values lie at or below each threshold (None / NaN never count)."""
    v = np.array([np.inf if x is None or not math.isfinite(x) else x for x in values], dtype=float)
    return (v[None, :] <= thresholds[:, None]).sum(axis=1)


def _nice_ticks(hi: float, n: int = 5) -> np.ndarray:
    raw = hi / n
    mag = 10 ** math.floor(math.log10(raw)) if raw > 0 else 1.0
    step = min((s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= raw), default=mag * 10)
    return np.arange(0.0, hi + 1e-9, step)


def threshold_plot(series: dict[str, list[float | None]], *, title: str, xlabel: str,
                   size: tuple[int, int] = (420, 640), x_max: float | None = None) -> np.ndarray:
    """An RGB uint8 (H, W, 3) plot of :func:`count_below` for each named series.

    Args:
        series: controller name -> per-trial values.
        title: the caption at the top.
        xlabel: the x axis' name, with its unit.
        size: (H, W) of the image in pixels.
        x_max: the right end of the x axis (default: the largest finite value, plus 5 %).
    """
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 40, 60
    finite = [x for vals in series.values() for x in vals if x is not None and math.isfinite(x)]
    hi_x = x_max if x_max is not None else (max(finite) * 1.05 if finite and max(finite) > 0 else 1.0)
    n_max = max((len(v) for v in series.values()), default=1) or 1
    px = lambda x: int(round(left + (w - left - right) * x / hi_x))  # noqa: E731
    py = lambda y: int(round(h - bottom - (h - top - bottom) * y / n_max))  # noqa: E731
    grey, black = (200, 200, 200), (0, 0, 0)
    for t in _nice_ticks(hi_x):
        cv2.line(img, (px(t), top), (px(t), h - bottom), grey, 1)
        label = f"{t:g}"
        cv2.putText(img, label, (px(t) - 4 * len(label), h - bottom + 18), FONT, 0.4, black, 1, cv2.LINE_AA)
    for t in _nice_ticks(float(n_max)):
        cv2.line(img, (left, py(t)), (w - right, py(t)), grey, 1)
        label = f"{t:g}"
        cv2.putText(img, label, (left - 10 - 8 * len(label), py(t) + 4), FONT, 0.4, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), black, 1)
    thresholds = np.linspace(0.0, hi_x, 400)
    for k, vals in enumerate(series.values()):
        counts = count_below(vals, thresholds)
        pts = np.array([[px(x), py(c)] for x, c in zip(thresholds, counts, strict=True)], np.int32)
        cv2.polylines(img, [pts], False, COLOURS[k % len(COLOURS)], 2, cv2.LINE_AA)
    # the legend, boxed in the lower right (the curves rise on the left and run along the top)
    widths = [cv2.getTextSize(name, FONT, 0.45, 1)[0][0] for name in series]
    box_w, box_h = 46 + max(widths, default=0) + 10, 18 * len(series) + 8
    x0, y0 = w - right - box_w - 10, h - bottom - box_h - 10
    cv2.rectangle(img, (x0, y0), (x0 + box_w, y0 + box_h), (255, 255, 255), -1)
    cv2.rectangle(img, (x0, y0), (x0 + box_w, y0 + box_h), (160, 160, 160), 1)
    for k, name in enumerate(series):
        y = y0 + 18 + 18 * k
        cv2.line(img, (x0 + 8, y - 4), (x0 + 36, y - 4), COLOURS[k % len(COLOURS)], 2, cv2.LINE_AA)
        cv2.putText(img, name, (x0 + 46, y), FONT, 0.45, black, 1, cv2.LINE_AA)
    cv2.putText(img, title, (left, top - 14), FONT, 0.55, black, 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (left + (w - left - right) // 2 - 4 * len(xlabel), h - 18), FONT, 0.45, black, 1,
                cv2.LINE_AA)
    ylabel = "trials below threshold"
    tmp = np.full((24, 8 * len(ylabel)), 255, np.uint8)
    cv2.putText(tmp, ylabel, (0, 16), FONT, 0.45, 0, 1, cv2.LINE_AA)
    rot = cv2.rotate(tmp, cv2.ROTATE_90_COUNTERCLOCKWISE)  # (8*len, 24)
    y0 = max(0, top + (h - top - bottom - rot.shape[0]) // 2)
    region = img[y0:y0 + rot.shape[0], 4:4 + rot.shape[1]]
    region[...] = np.minimum(region, rot[: region.shape[0], : region.shape[1], None])
    return img
