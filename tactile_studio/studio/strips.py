"""Film-strip images: frames side by side (or in rows), labelled, as one RGB ``uint8`` array.

Every tile is shown at the model size (48x64) upscaled by an integer factor with nearest
neighbour, so the pixels the model sees stay visible. Inputs may be RGB ``uint8 (H, W, 3)``
at any size, or model outputs: float in [0, 1] shaped ``(3, H, W)`` or ``(H, W, 3)``.

Readable at the size they are shown: the panels fit an image to their width (about 360
px), so the studio draws strips at ``PANEL_SCALE`` (256 px tiles) in at most
``PANEL_COLS`` columns, and every label grows with its tile (:func:`label_bar`). viser's
image element has an expand button (hover the image) that opens it in a modal at up to its
natural size, so a strip drawn at 256 px tiles enlarges to them.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from tactile_studio.rig import MODEL_SIZE, to_model_image

BACKGROUND = (30, 30, 30)
LABEL_COLOR = (235, 235, 235)
FONT = cv2.FONT_HERSHEY_SIMPLEX
PANEL_SCALE = 4  # 48x64 tiles drawn at 192x256: three across fit a panel at ~120 px, the modal shows them whole
PANEL_COLS = 3  # tiles per row in a panel (each ~120 px wide there; five were ~60 px)


def label_height(width_px: int) -> int:
    """The label bar's height for a tile ``width_px`` wide: 14 px at 128 px, growing with the tile
    (about 15 % of its width), so a label shrunk with its tile to a panel's width stays readable."""
    return max(14, int(round(0.15 * width_px - 5)))


def label_bar(text: str, width_px: int, *, height_px: int | None = None, color=LABEL_COLOR,
              max_lines: int = 3) -> np.ndarray:
    """``text`` in a bar ``width_px`` wide, one line of ``height_px`` (the font fills it) per line.

    A label that does not fit shrinks a little, then wraps at spaces onto up to ``max_lines``
    lines (the bar grows), and only then is its end cut: the image's label is part of the
    image, so a cut label stays cut when the picture is enlarged.
    """
    h = height_px or label_height(width_px)
    scale = h / 36.0
    thickness = 1 if h < 24 else 2
    room = width_px - 4
    fits = lambda line: cv2.getTextSize(line, FONT, scale, thickness)[0][0] <= room  # noqa: E731
    smallest = 0.75 * scale  # a long label shrinks a little before it wraps
    while scale > smallest and not fits(text):
        scale *= 0.95
    lines = [text]
    if not fits(text):
        lines = []
        for word in text.split(" "):
            if lines and fits(f"{lines[-1]} {word}"):
                lines[-1] = f"{lines[-1]} {word}"
                continue
            while not fits(word):  # a word wider than the bar (a long file name) breaks where it must
                cut = max(1, next(n for n in range(len(word), 0, -1) if fits(word[:n]) or n == 1))
                lines.append(word[:cut])
                word = word[cut:]
            lines.append(word)
        if len(lines) > max_lines:
            lines = lines[:max_lines - 1] + [" ".join(lines[max_lines - 1:])]
    bar = np.full((h * len(lines), max(1, width_px), 3), BACKGROUND, np.uint8)
    for i, line in enumerate(lines):
        while line and not fits(line):
            line = line[:-1]
        cv2.putText(bar, line, (3, (i + 1) * h - max(3, int(round(0.27 * h)))), FONT, scale, color, thickness,
                    cv2.LINE_AA)
    return bar


def labelled(image: np.ndarray, label: str | None) -> np.ndarray:
    """``image`` (RGB uint8, any size) with a label bar on top (none when ``label`` is empty)."""
    image = as_rgb_uint8(image)
    if not label:
        return image
    return np.concatenate([label_bar(label, image.shape[1]), image], axis=0)


def as_rgb_uint8(image) -> np.ndarray:
    """A frame as RGB ``uint8 (H, W, 3)``: accepts uint8 HWC, float [0, 1] HWC or CHW (e.g. a torch tensor)."""
    arr = np.asarray(image.detach().cpu().numpy() if hasattr(image, "detach") else image)
    if arr.ndim == 3 and arr.shape[0] == 3 and arr.shape[2] != 3:
        arr = np.transpose(arr, (1, 2, 0))  # (3, H, W) -> (H, W, 3)
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"expected an RGB frame (H, W, 3) or (3, H, W), got shape {arr.shape}")
    if arr.dtype != np.uint8:
        arr = np.clip(np.nan_to_num(arr.astype(np.float32)) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(arr)


def tile(image, *, scale: int = 3, label: str | None = None, size: tuple[int, int] = MODEL_SIZE) -> np.ndarray:
    """One frame at the model size, upscaled ``scale`` times, with an optional label bar on top."""
    if image is None:
        small = np.full((*size, 3), 70, np.uint8)
    else:
        small = to_model_image(as_rgb_uint8(image), size)
    big = cv2.resize(small, (size[1] * scale, size[0] * scale), interpolation=cv2.INTER_NEAREST)
    if image is None:
        cv2.line(big, (0, 0), (big.shape[1] - 1, big.shape[0] - 1), (110, 110, 110), 1)
        cv2.line(big, (0, big.shape[0] - 1), (big.shape[1] - 1, 0), (110, 110, 110), 1)
    return labelled(big, label)


def hstack(tiles: Sequence[np.ndarray], *, gap_px: int = 4) -> np.ndarray:
    """Tiles of equal height side by side with a gap (tiles of other heights are padded at the bottom)."""
    if not tiles:
        raise ValueError("nothing to put in a strip")
    height = max(t.shape[0] for t in tiles)
    parts = []
    for i, t in enumerate(tiles):
        if t.shape[0] < height:
            t = np.concatenate([t, np.full((height - t.shape[0], t.shape[1], 3), BACKGROUND, np.uint8)], axis=0)
        if i:
            parts.append(np.full((height, gap_px, 3), BACKGROUND, np.uint8))
        parts.append(t)
    return np.concatenate(parts, axis=1)


def film_strip(goal, current, predicted: Sequence = (), *, scale: int = 3, gap_px: int = 4,
               labels: bool = True, steps: Sequence[int] | None = None, current_label: str = "now") -> np.ndarray:
    """The MPC strip: goal | current | predicted frames, as one RGB uint8 image.

    Args:
        goal: the goal image (any size; None draws an empty tile).
        current: the frame the controller sees now (any size; None draws an empty tile).
        predicted: the best plan's predicted frames, in order (each HWC uint8 or float [0, 1]
            HWC/CHW, e.g. ``predictions[0, t]`` of a ``(B, T, 3, H, W)`` output).
        scale: integer upscaling of the 48x64 tiles.
        gap_px: pixels between tiles; a wider gap separates goal | current from the plan.
        labels: draw "goal", "now", "t+1", ... above the tiles.
        steps: how far ahead each predicted frame is (its "t+k" label); default 1, 2, ...
            (pass e.g. 3, 6, 9 when showing every third frame of a plan).
        current_label: the label of the current frame's tile.

    Returns:
        RGB uint8 ``(h, w, 3)``.
    """
    tiles = [tile(goal, scale=scale, label="goal" if labels else None),
             tile(current, scale=scale, label=current_label if labels else None)]
    head = hstack(tiles, gap_px=gap_px)
    if not len(predicted):
        return head
    ahead = list(steps) if steps is not None else list(range(1, len(predicted) + 1))
    if len(ahead) != len(predicted):
        raise ValueError(f"{len(predicted)} predicted frames but {len(ahead)} step labels")
    plan = hstack([tile(p, scale=scale, label=f"t+{k}" if labels else None) for k, p in zip(ahead, predicted, strict=True)],
                  gap_px=gap_px)
    return hstack([head, plan], gap_px=3 * gap_px)


def frames_grid(frames, *, scale: int = 2, cols: int = 8, gap_px: int = 2, labels: bool = True,
                first_index: int = 0) -> np.ndarray:
    """An episode's frames in rows of ``cols``, labelled by step, as one RGB uint8 image.

    Args:
        frames: ``(T, H, W, 3)`` uint8 (an episode's ``images``) or a sequence of frames.
        scale: integer upscaling of the 48x64 tiles.
        cols: tiles per row.
        first_index: the step number of the first frame (for the labels).
    """
    frames = list(frames)
    if not frames:
        raise ValueError("no frames to show")
    tiles = [tile(f, scale=scale, label=f"t={first_index + i}" if labels else None) for i, f in enumerate(frames)]
    return grid(tiles, cols=cols, gap_px=gap_px)


def grid(tiles: Sequence[np.ndarray], *, cols: int = 8, gap_px: int = 2) -> np.ndarray:
    """Prepared tiles (RGB uint8, same size) in rows of ``cols``; the last row is padded."""
    if not tiles:
        raise ValueError("no tiles to lay out")
    tiles = list(tiles)
    if len(tiles) > cols:
        tiles += [np.full_like(tiles[0], BACKGROUND)] * (-len(tiles) % cols)
    rows = [hstack(tiles[r:r + cols], gap_px=gap_px) for r in range(0, len(tiles), cols)]
    out = []
    for i, row in enumerate(rows):
        if i:
            out.append(np.full((gap_px, row.shape[1], 3), BACKGROUND, np.uint8))
        out.append(row)
    return np.concatenate(out, axis=0)


def vstack(images: Sequence[np.ndarray], *, gap_px: int = 6) -> np.ndarray:
    """Images one above the other, left-aligned, narrower ones padded on the right."""
    images = [as_rgb_uint8(im) for im in images if im is not None]
    if not images:
        raise ValueError("nothing to stack")
    width = max(im.shape[1] for im in images)
    out = []
    for i, im in enumerate(images):
        if im.shape[1] < width:
            im = np.concatenate([im, np.full((im.shape[0], width - im.shape[1], 3), BACKGROUND, np.uint8)], axis=1)
        if i:
            out.append(np.full((gap_px, width, 3), BACKGROUND, np.uint8))
        out.append(im)
    return np.concatenate(out, axis=0)


def caption(text: str, width: int, *, height: int = 16) -> np.ndarray:
    """A bar of ``width`` pixels holding one line of text (headings inside a composed image)."""
    return label_bar(text, width, height_px=height)


def thinned(frames: Sequence, at_most: int) -> tuple[list, list[int]]:
    """At most ``at_most`` frames of a plan, evenly strided (the last always kept), and how far
    ahead each is (1-based)."""
    n = len(frames)
    if n == 0:
        return [], []
    stride = max(1, -(-n // max(1, int(at_most))))
    ahead = list(range(stride, n + 1, stride))
    if not ahead or ahead[-1] != n:
        ahead.append(n)
    return [frames[k - 1] for k in ahead], ahead


def titled(title: str, body: np.ndarray, *, width: int | None = None) -> list[np.ndarray]:
    """A heading bar (sized for panel-scale tiles) over ``body``: two rows for :func:`vstack`."""
    return [caption(title, width or body.shape[1], height=label_height(64 * PANEL_SCALE)), body]


def compare_rows(predicted: Sequence, actual: Sequence, *, first_step: int = 0, scale: int = 2, cols: int = 8,
                 gap_px: int = 2, ahead: Sequence[int] | None = None) -> np.ndarray:
    """A plan's predicted frames against the real frames that followed, in pairs of rows.

    Args:
        predicted: frames t+1 .. t+H the model predicted at step ``first_step``.
        actual: the real frames that followed (may be shorter than ``predicted``: the run
            ended; missing ones are drawn as empty tiles).
        first_step: the control step the plan was made at (labels show absolute steps).
        cols: tiles per row; each chunk of ``cols`` gives a "pred" row and a "real" row.
        ahead: how far ahead each predicted frame is (default 1, 2, ...; e.g. 3, 6, 9 for
            every third frame of a plan, with ``actual`` the real frames at those steps).
    """
    predicted = list(predicted)
    if not predicted:
        raise ValueError("no predicted frames to compare")
    actual = list(actual)
    ahead = list(range(1, len(predicted) + 1)) if ahead is None else list(ahead)
    rows = []
    for c0 in range(0, len(predicted), cols):
        idx = range(c0, min(c0 + cols, len(predicted)))
        rows.append(hstack([tile(predicted[i], scale=scale, label=f"pred {first_step + ahead[i]}") for i in idx],
                           gap_px=gap_px))
        real = hstack([tile(actual[i] if i < len(actual) else None, scale=scale,
                            label=f"real {first_step + ahead[i]}") for i in idx], gap_px=gap_px)
        rows.append(vstack([rows.pop(), real], gap_px=gap_px))
    return vstack(rows, gap_px=4 * gap_px)

