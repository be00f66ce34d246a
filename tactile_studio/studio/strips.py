"""Film-strip images: frames side by side (or in rows), labelled, as one RGB ``uint8`` array.

Every tile is shown at the model size (48x64) upscaled by an integer factor with nearest
neighbour, so the pixels the model sees stay visible. Inputs may be RGB ``uint8 (H, W, 3)``
at any size, or model outputs: float in [0, 1] shaped ``(3, H, W)`` or ``(H, W, 3)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from tactile_studio.rig import MODEL_SIZE, to_model_image

BACKGROUND = (30, 30, 30)
LABEL_COLOR = (235, 235, 235)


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
    if label:
        bar_h = 14
        bar = np.full((bar_h, big.shape[1], 3), BACKGROUND, np.uint8)
        cv2.putText(bar, label[:24], (2, bar_h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, LABEL_COLOR, 1, cv2.LINE_AA)
        big = np.concatenate([bar, big], axis=0)
    return big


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
               labels: bool = True) -> np.ndarray:
    """The MPC strip: goal | current | predicted frames, as one RGB uint8 image.

    Args:
        goal: the goal image (any size; None draws an empty tile).
        current: the frame the controller sees now (any size; None draws an empty tile).
        predicted: the best plan's predicted frames, in order (each HWC uint8 or float [0, 1]
            HWC/CHW, e.g. ``predictions[0, t]`` of a ``(B, T, 3, H, W)`` output).
        scale: integer upscaling of the 48x64 tiles.
        gap_px: pixels between tiles; a wider gap separates goal | current from the plan.
        labels: draw "goal", "now", "t+1", ... above the tiles.

    Returns:
        RGB uint8 ``(h, w, 3)``.
    """
    tiles = [tile(goal, scale=scale, label="goal" if labels else None),
             tile(current, scale=scale, label="now" if labels else None)]
    head = hstack(tiles, gap_px=gap_px)
    if not len(predicted):
        return head
    plan = hstack([tile(p, scale=scale, label=f"t+{i + 1}" if labels else None) for i, p in enumerate(predicted)],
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
