"""Live curves for the Jobs panel, drawn with OpenCV: the training and validation loss on a
log axis, a run's cost per step on a linear one.

A picture rather than viser's uPlot element: uPlot keeps the y range of the first data it
was given when later data arrives (viser updates it without rescaling), so a curve that
left that range vanished mid-run, and its default tick labels for losses near 1e-3 all read
"0". Here every redraw fits the axes to all the data, and the tick labels are computed
(:func:`log_ticks`, :func:`linear_ticks`) so that they are distinct and a test can read them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

FONT = cv2.FONT_HERSHEY_SIMPLEX
COLORS = ((31, 119, 180), (230, 110, 20), (44, 160, 44), (214, 39, 40))  # RGB, one per series in order
BACKGROUND = (255, 255, 255)
AXIS = (90, 90, 90)
GRID = (228, 228, 228)
MINOR_GRID = (242, 242, 242)  # the unlabelled 2..9 x 10^k lines of a log axis
TEXT = (40, 40, 40)
MARKER = (200, 0, 160)  # the vertical line at the step on show (a replay's time slider)
SIZE = (390, 600)  # (H, W) px: about twice the ~280 px the jobs panel shows it at, so the text stays smooth
LOG_MANTISSAS = ((1,), (1, 3), (1, 2, 5), (1, 2, 3, 5), (1, 2, 3, 4, 5, 6, 7, 8, 9))  # coarse to fine
MIN_TICK_GAP = 0.09  # of the axis: log ticks closer than this crowd their labels


@dataclass(frozen=True)
class Series:
    """One curve: ``y`` against ``x``, equal lengths; non-finite (or, on a log axis, non-positive) points are skipped."""

    label: str
    x: Sequence[float]
    y: Sequence[float]
    markers: bool = False  # a dot at each point (sparse series such as the validation loss)


@dataclass(frozen=True)
class Tick:
    value: float
    label: str


def format_tick(value: float) -> str:
    """A short label: ``0``, ``0.25``, ``12``, ``1e-3``, ``3e-4``, ``2.5e-5``, ``1e4``."""
    if value == 0:
        return "0"
    if 1e-2 <= abs(value) < 1e4:
        return f"{value:.6g}"
    mantissa, exponent = f"{value:.6e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


def log_ticks(lo: float, hi: float, *, max_ticks: int = 7) -> tuple[list[Tick], float, float]:
    """Ticks for a log axis covering ``[lo, hi]`` (both > 0): (ticks, axis low, axis high).

    The axis is the data's range, padded a little; the ticks are the values m x 10^k inside
    it for the finest set of mantissas (1; 1, 3; 1, 2, 5; 1, 2, 3, 5; 1..9) whose ticks stay
    :data:`MIN_TICK_GAP` apart, at most ``max_ticks``. A range too narrow for two ticks is
    widened to the nearest ticks either side, so there are always two or more, all different.
    """
    if not (lo > 0 and hi > 0 and math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"a log axis needs a positive finite range, got [{lo}, {hi}]")
    lo, hi = min(lo, hi), max(lo, hi)
    pad = max(0.04 * math.log10(hi / lo), 0.02)  # decades
    lo, hi = lo / 10 ** pad, hi * 10 ** pad
    span = math.log10(hi / lo)
    chosen: list[float] = []
    for mantissas in LOG_MANTISSAS:
        inside = [v for v in _nice_values(lo, hi, mantissas) if lo <= v <= hi]
        if len(inside) < 2:
            continue
        if not chosen and len(inside) > max_ticks:  # many decades: every k-th of them
            chosen = inside[::math.ceil(len(inside) / max_ticks)]
            break
        gap = min(math.log10(b / a) for a, b in zip(inside, inside[1:], strict=False)) / span
        if gap < MIN_TICK_GAP or len(inside) > max_ticks:
            break
        chosen = inside
    if len(chosen) < 2:  # narrower than two neighbouring ticks: widen to them
        values = _nice_values(lo, hi, LOG_MANTISSAS[-1])
        chosen = [max(v for v in values if v < lo), *(v for v in values if lo <= v <= hi),
                  min(v for v in values if v > hi)]
        lo, hi = chosen[0], chosen[-1]
    return [Tick(v, format_tick(v)) for v in chosen], lo, hi


def _nice_values(lo: float, hi: float, mantissas: tuple[int, ...]) -> list[float]:
    """Every m x 10^k for m in ``mantissas`` from a decade below ``lo`` to one above ``hi``, ascending."""
    values = [m * 10.0 ** k for k in range(math.floor(math.log10(lo)) - 1, math.ceil(math.log10(hi)) + 2)
              for m in mantissas]
    return sorted(float(f"{v:.6g}") for v in values)  # 3 * 10**-4 -> 0.0003 exactly, so labels are clean


def linear_ticks(lo: float, hi: float, *, target: int = 5) -> tuple[list[Tick], float, float]:
    """Ticks for a linear axis covering ``[lo, hi]``: (ticks, axis low, axis high), with a nice step
    (1, 2, 2.5 or 5 x 10^k) and as many decimals as the step needs, so every label differs."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"a linear axis needs a finite range, got [{lo}, {hi}]")
    lo, hi = min(lo, hi), max(lo, hi)
    if hi - lo < 1e-12:
        pad = abs(hi) * 0.1 or 1.0
        lo, hi = lo - pad, hi + pad
    raw = (hi - lo) / target
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= raw * (1 - 1e-9))
    start, end = math.floor(lo / step + 1e-9) * step, math.ceil(hi / step - 1e-9) * step
    count = int(round((end - start) / step)) + 1
    decimals = max(0, -math.floor(math.log10(step) + 1e-9) + (1 if round(step / mag, 6) == 2.5 else 0))
    values = [start + i * step for i in range(count)]
    small = 0 < step < 1e-3
    ticks = [Tick(v, format_tick(float(f"{v:.6g}")) if small else f"{v:.{decimals}f}") for v in values]
    return [Tick(t.value, "0" if abs(t.value) < step * 1e-6 else t.label) for t in ticks], start, end


def _points(series: Series, log_y: bool) -> np.ndarray:
    x = np.asarray(series.x, dtype=float).ravel()
    y = np.asarray(series.y, dtype=float).ravel()
    if x.shape != y.shape:
        raise ValueError(f"series {series.label!r}: {x.size} x values but {y.size} y values")
    keep = np.isfinite(x) & np.isfinite(y) & ((y > 0) if log_y else True)
    return np.stack([x[keep], y[keep]], axis=1)  # (N, 2)


@dataclass(frozen=True)
class Plot:
    """A drawn plot and what its axes say."""

    image: np.ndarray  # RGB uint8 (H, W, 3)
    x_ticks: list[Tick]
    y_ticks: list[Tick]
    frame_px: tuple[int, int, int, int] | None = None  # (left, top, right, bottom) of the axes' box
    legend_px: tuple[int, int, int, int] | None = None  # (x0, y0, x1, y1) of the legend, above the box


def plot_curves(series: Sequence[Series], *, title: str, xlabel: str = "step", log_y: bool = False,
                y_from_zero: bool = False, size: tuple[int, int] = SIZE, note: str | None = None,
                marker_x: float | None = None, empty: str = "waiting for the first points") -> Plot:
    """Draw ``series`` on shared axes fitted to all their points.

    Args:
        series: the curves, drawn in order in :data:`COLORS`; a legend names them.
        title: the caption at the top.
        xlabel: the x axis' name.
        log_y: a log y axis (non-positive values are left out).
        y_from_zero: a linear y axis that starts at 0 (a distance, a cost).
        size: (H, W) of the image in pixels.
        note: a line under the title when there is nothing to draw yet (or always, if given).
        marker_x: where to draw a vertical marker (the step on show in a replay), in x units.
        empty: what the plot says when there are no points.
    """
    h, w = size
    img = np.full((h, w, 3), BACKGROUND, np.uint8)
    scale = w / 600.0  # the sizes below are for a 600 px wide picture shown ~280 px wide
    fs, thick = 0.9 * scale, max(1, int(round(2 * scale)))
    pts = [_points(s, log_y) for s in series]
    cv2.putText(img, title, (int(12 * scale), int(34 * scale)), FONT, 1.0 * scale, TEXT, thick, cv2.LINE_AA)
    if note:
        cv2.putText(img, note, (int(12 * scale), int(66 * scale)), FONT, fs * 0.9, (110, 110, 110), 1, cv2.LINE_AA)
    if not any(len(p) for p in pts):
        text = empty
        tw = cv2.getTextSize(text, FONT, fs, thick)[0][0]
        cv2.putText(img, text, ((w - tw) // 2, h // 2), FONT, fs, (150, 150, 150), thick, cv2.LINE_AA)
        return Plot(img, [], [])
    allp = np.concatenate([p for p in pts if len(p)])
    x_ticks, x0, x1 = linear_ticks(float(allp[:, 0].min()), float(allp[:, 0].max()))
    y_lo, y_hi = float(allp[:, 1].min()), float(allp[:, 1].max())
    if log_y:
        y_ticks, y0, y1 = log_ticks(y_lo, y_hi)
    else:
        y_ticks, y0, y1 = linear_ticks(min(0.0, y_lo) if y_from_zero else y_lo, y_hi)
    label_w = max(cv2.getTextSize(t.label, FONT, fs, thick)[0][0] for t in y_ticks)
    left, right = int(label_w + 22 * scale), w - int(22 * scale)
    top, bottom = int((84 if note else 54) * scale), h - int(70 * scale)
    # The legend is one row above the axes' box, never inside it: inside, it hid whatever curve
    # ran through its corner (the validation loss, late in a run, in the top right).
    legend_row = _legend_row(series, pts, left, top, fs, thick, scale)
    if legend_row is not None:
        top = legend_row[3] + int(8 * scale)

    def px(x: np.ndarray) -> np.ndarray:
        return left + (x - x0) / (x1 - x0 or 1.0) * (right - left)

    def py(y: np.ndarray) -> np.ndarray:
        if log_y:
            t = (np.log10(y) - math.log10(y0)) / (math.log10(y1) - math.log10(y0))
        else:
            t = (y - y0) / (y1 - y0 or 1.0)
        return bottom - t * (bottom - top)

    if log_y and math.log10(y1 / y0) < 3:
        labelled = {t.value for t in y_ticks}
        for v in _nice_values(y0, y1, LOG_MANTISSAS[-1]):
            if y0 <= v <= y1 and v not in labelled:
                y = int(round(float(py(np.array(v)))))
                cv2.line(img, (left, y), (right, y), MINOR_GRID, 1)
    for t in y_ticks:
        y = int(round(float(py(np.array(t.value)))))
        cv2.line(img, (left, y), (right, y), GRID, 1)
        size_t = cv2.getTextSize(t.label, FONT, fs, thick)[0]
        cv2.putText(img, t.label, (left - size_t[0] - int(8 * scale), y + size_t[1] // 2), FONT, fs, TEXT, thick,
                    cv2.LINE_AA)
    for t in x_ticks:
        x = int(round(float(px(np.array(t.value)))))
        cv2.line(img, (x, top), (x, bottom), GRID, 1)
        size_t = cv2.getTextSize(t.label, FONT, fs, thick)[0]
        x_text = min(max(0, x - size_t[0] // 2), w - size_t[0] - 2)  # the end labels stay inside the picture
        cv2.putText(img, t.label, (x_text, bottom + size_t[1] + int(12 * scale)), FONT, fs, TEXT, thick, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (right, bottom), AXIS, 1)
    size_x = cv2.getTextSize(xlabel, FONT, fs, thick)[0]
    cv2.putText(img, xlabel, ((left + right - size_x[0]) // 2, h - int(8 * scale)), FONT, fs, TEXT, thick,
                cv2.LINE_AA)
    for k, (s, p) in enumerate(zip(series, pts, strict=True)):
        if not len(p):
            continue
        color = COLORS[k % len(COLORS)]
        xy = np.stack([px(p[:, 0]), py(p[:, 1])], axis=1).round().astype(np.int32)  # (N, 2) pixel coordinates
        if len(xy) > 1:
            cv2.polylines(img, [xy.reshape(-1, 1, 2)], False, color, max(2, thick + 1), cv2.LINE_AA)
        if s.markers or len(xy) == 1:
            for x, y in xy:
                cv2.circle(img, (int(x), int(y)), max(3, int(5 * scale)), color, -1, cv2.LINE_AA)
    if marker_x is not None and math.isfinite(marker_x):
        x = int(round(float(px(np.array(min(max(float(marker_x), x0), x1))))))
        cv2.line(img, (x, top), (x, bottom), MARKER, max(2, thick))
    if legend_row is not None:
        _draw_legend(img, series, pts, legend_row, fs, thick, scale)
    return Plot(img, x_ticks, y_ticks, frame_px=(left, top, right, bottom), legend_px=legend_row)


def _legend_row(series, pts, left: int, top: int, fs: float, thick: int, scale: float):
    """Where the legend goes: (x0, y0, x1, y1), a row starting at the axes' left edge where their box
    would start; None when there is nothing to name."""
    shown = [s for s, p in zip(series, pts, strict=True) if len(p)]
    if len(shown) < 2 and not any(s.label for s in shown):
        return None
    fs *= 0.85
    width = sum(cv2.getTextSize(s.label, FONT, fs, thick)[0][0] + int(60 * scale) for s in shown)
    return (left, top, left + width, top + int(28 * scale))


def _draw_legend(img, series, pts, row, fs: float, thick: int, scale: float) -> None:
    fs *= 0.85
    x, y0, _, y1 = row
    y = y1 - int(8 * scale)
    for k, (s, p) in enumerate(zip(series, pts, strict=True)):
        if not len(p):
            continue
        color = COLORS[k % len(COLORS)]
        cv2.line(img, (x, y - int(7 * scale)), (x + int(28 * scale), y - int(7 * scale)), color, max(2, thick + 1),
                 cv2.LINE_AA)
        cv2.putText(img, s.label, (x + int(34 * scale), y), FONT, fs, TEXT, thick, cv2.LINE_AA)
        x += cv2.getTextSize(s.label, FONT, fs, thick)[0][0] + int(60 * scale)
