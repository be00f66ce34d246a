"""Reading the die's top face from a tactile frame: the face reader of ``benchmarks/die_model_study.py``.

A 1-nearest-neighbour classifier on canonical imprint crops (:class:`FaceClassifier`): the
difference to the no-contact background is cropped around the imprint's energy centroid,
turned by the triangle's orientation, high-passed and scaled to unit length, and the label
of the nearest bank frame wins. It reads true frames at 48x64 ("full") and frames at a
model's size ("model": area-downsampled, as a predictor sees and predicts them), so the
study can ask whether a model's predicted frames show the face the die really turned to.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

FULL = (48, 64)  # the recorded frames
FLOOR_FRAC = 0.1  # imprint energy below this share of the frame's peak is ignored (as the centroid baseline)
CROP_PX = 12  # side of the classifier's canonical crop, in 48x64 pixels (the numeral, not the triangle's edges)


def to_float(images: np.ndarray) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float (..., 3, H, W) in [0, 1]."""
    x = torch.from_numpy(np.ascontiguousarray(images))
    return x.movedim(-1, -3).float() / 255.0


def area(frames: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Area-downsample (N, 3, H, W) to ``size`` (what the model does to its inputs and targets)."""
    return frames if tuple(frames.shape[-2:]) == tuple(size) else F.interpolate(frames, size=size, mode="area")


def high_pass(x: torch.Tensor) -> torch.Tensor:
    """(N, 3, k, k) minus its 3x3 box blur: keeps the numeral's strokes, drops the broad shading."""
    return x - F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), 3, stride=1)


def canonical_crops(diff: torch.Tensor, crop: int = CROP_PX) -> torch.Tensor:
    """(N, 3, H, W) differences to the background -> (N, 3, crop, crop) around the imprint.

    The crop is centred on the imprint's energy centroid and rotated by the phase of its
    third circular moment (the triangle's orientation modulo 120 degrees), so the same face
    lands on the same pixels wherever the die lies, up to a third of a turn (the triangle's
    symmetry): the bank needs frames of each face turned every way. A crop of a face turned by
    a third is no substitute: the sensor's lights colour each edge by the direction it faces.
    """
    n, _, h, w = diff.shape
    energy = (diff ** 2).sum(1)
    peak = energy.flatten(1).amax(1).clamp_min(1e-12)
    weight = (energy - FLOOR_FRAC * peak[:, None, None]).clamp_min(0.0)
    total = weight.sum((1, 2)).clamp_min(1e-12)
    xs = torch.arange(w, dtype=diff.dtype)
    ys = torch.arange(h, dtype=diff.dtype)
    cx = (weight.sum(1) * xs).sum(1) / total
    cy = (weight.sum(2) * ys).sum(1) / total
    dx = xs[None, None, :] - cx[:, None, None]
    dy = ys[None, :, None] - cy[:, None, None]
    re, im = dx ** 3 - 3 * dx * dy ** 2, 3 * dx ** 2 * dy - dy ** 3  # (dx + i dy)^3
    angle = torch.atan2((weight * im).sum((1, 2)), (weight * re).sum((1, 2))) / 3
    cos, sin = angle.cos(), angle.sin()
    theta = torch.zeros(n, 2, 3, dtype=diff.dtype)
    theta[:, 0, 0], theta[:, 0, 1] = cos * crop / w, -sin * crop / w
    theta[:, 1, 0], theta[:, 1, 1] = sin * crop / h, cos * crop / h
    theta[:, 0, 2], theta[:, 1, 2] = (cx + 0.5) / w * 2 - 1, (cy + 0.5) / h * 2 - 1
    grid = F.affine_grid(theta, (n, 3, crop, crop), align_corners=False)
    return F.grid_sample(diff, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class FaceClassifier:
    """1-nearest-neighbour top-face classifier on canonical imprint crops.

    Feature of a frame: its difference to the no-contact background, cropped around the
    imprint (:func:`canonical_crops`), high-passed, scaled to unit length; the label of the
    bank frame at the least L2 distance wins. Two banks from the same training frames: one
    at 48x64, and one of the frames area-downsampled to 24x32 (then bilinearly brought back
    to 48x64 so the same crop geometry applies) for the 24x32 queries: true downsampled
    frames and the model's predictions.
    """

    def __init__(self, background: torch.Tensor, model_size: tuple[int, int]):
        self.model_size = tuple(model_size)
        self.background = {"full": background, "model": self._low(background[None])[0]}
        self.bank: dict[str, torch.Tensor] = {}
        self.labels = torch.empty(0, dtype=torch.long)

    def _low(self, frames: torch.Tensor) -> torch.Tensor:
        """48x64 frames as the model sees them: area-downsampled to its size, shown at 48x64."""
        return self.up(area(frames, self.model_size))

    @staticmethod
    def up(frames: torch.Tensor) -> torch.Tensor:
        """Model-size frames brought to 48x64 (bilinear), to share the 48x64 crop geometry."""
        return F.interpolate(frames, size=FULL, mode="bilinear", align_corners=False)

    def features(self, frames: torch.Tensor, level: str) -> torch.Tensor:
        """(N, 3, 48, 64) frames at ``level`` "full" or "model" (already low-passed) -> (N, D)."""
        crops = high_pass(canonical_crops(frames - self.background[level])).flatten(1)
        return crops / crops.norm(dim=1, keepdim=True).clamp_min(1e-9)

    def add(self, frames48: torch.Tensor, labels: torch.Tensor) -> None:
        """Add true 48x64 training frames to both banks."""
        for level, frames in (("full", frames48), ("model", self._low(frames48))):
            feats = self.features(frames, level)
            self.bank[level] = feats if level not in self.bank else torch.cat([self.bank[level], feats])
        self.labels = torch.cat([self.labels, labels.long()])

    def classify(self, frames: torch.Tensor, level: str, chunk: int = 2048) -> np.ndarray:
        """Faces of (N, 3, H, W) frames: 48x64 with level "full", model size with level "model"."""
        if level == "model":
            frames = self.up(frames) if tuple(frames.shape[-2:]) != FULL else self._low(frames)
        feats = self.features(frames, level)
        best = [(feats[i:i + chunk] @ self.bank[level].T).argmax(1) for i in range(0, len(feats), chunk)]
        return self.labels[torch.cat(best)].numpy() if best else np.empty(0, np.int64)
