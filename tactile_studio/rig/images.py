"""Image helpers shared by every sensor: sizes and the model image."""

from __future__ import annotations

import cv2
import numpy as np

from tactile_studio.rig.base import MODEL_SIZE


def to_model_image(frame: np.ndarray, size: tuple[int, int] = MODEL_SIZE) -> np.ndarray:
    """Area-downsample an RGB frame ``uint8 (H, W, 3)`` to ``size`` = (h, w), as the paper's 48x64."""
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an RGB image (H, W, 3), got shape {frame.shape}")
    h, w = size
    if frame.shape[:2] == (h, w):
        return frame.copy()
    return cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
