"""Image helpers shared by every sensor: sizes and the model image."""

from __future__ import annotations

import numpy as np

from tactile_studio.rig.base import MODEL_SIZE


def to_model_image(frame: np.ndarray, size: tuple[int, int] = MODEL_SIZE) -> np.ndarray:
    """Area-downsample an RGB frame ``uint8 (H, W, 3)`` to ``size`` = (h, w), as the paper's 48x64."""
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an RGB image (H, W, 3), got shape {frame.shape}")
    h, w = size
    if frame.shape[:2] == (h, w):
        return frame.copy()
    import cv2  # on first use: drivers that never make a model image do not load OpenCV

    return cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)


def contact_energy(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """(H, W) float32: squared RGB difference to a no-contact frame, summed over channels."""
    if frame.shape != background.shape:
        raise ValueError(f"frame {frame.shape} and background {background.shape} differ in shape")
    diff = frame.astype(np.float32) - background.astype(np.float32)
    return np.einsum("hwc,hwc->hw", diff, diff)


def pressure_centroid_px(frame: np.ndarray, background: np.ndarray, *, floor_frac: float = 0.1) -> np.ndarray | None:
    """The paper's pressure centre: the centroid of the squared difference to a blank frame.

    Energy below ``floor_frac`` of the peak is ignored so that sensor noise far from the
    contact does not pull the centroid toward the image centre.

    Returns:
        (2,) float ``(col, row)`` in pixels, or None when nothing stands out of the noise.
    """
    energy = contact_energy(frame, background)
    peak = float(energy.max())
    if peak <= 0.0:
        return None
    weight = np.clip(energy - floor_frac * peak, 0.0, None)
    total = float(weight.sum())
    if total <= 0.0:
        return None
    cols = np.arange(weight.shape[1], dtype=np.float64)
    rows = np.arange(weight.shape[0], dtype=np.float64)
    return np.array([(weight.sum(axis=0) * cols).sum() / total, (weight.sum(axis=1) * rows).sum() / total])
