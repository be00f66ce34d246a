"""Held-out evaluation: per-step MSE against copy-last-frame, and prediction strips (paper Fig. 4)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from tactile_studio.data.dataset import TrainingWindows
from tactile_studio.imageio import write_png
from tactile_studio.model.predictor import TactilePredictor


@dataclass(frozen=True)
class Evaluation:
    per_step_mse: np.ndarray  # (F,) model, at the model's resolution
    per_step_copy_last: np.ndarray  # (F,) baseline: every future frame = the last context frame
    windows: int

    def ratio_at(self, step: int) -> float:
        """Model MSE / copy-last MSE at future step ``step`` (1-based)."""
        return float(self.per_step_mse[step - 1] / self.per_step_copy_last[step - 1])


@torch.no_grad()
def evaluate(model: TactilePredictor, data_dir: Path, *, split: str = "val", max_windows: int = 512,
             batch_size: int = 64, seed: int = 0) -> Evaluation:
    """Per-step MSE over the horizon on held-out episodes (the split of training with ``seed``)."""
    model.eval()
    c = model.context_frames
    ds = TrainingWindows(data_dir, split=split, context=c, future=min(15, _max_future(data_dir, c)), seed=seed)
    n = min(len(ds), max_windows)
    sums, base, count = None, None, 0
    for i0 in range(0, n, batch_size):
        items = [ds[i] for i in range(i0, min(n, i0 + batch_size))]
        context = torch.stack([it["context"] for it in items])
        future = torch.stack([it["future"] for it in items])
        actions = torch.stack([it["actions"] for it in items])
        b, f = future.shape[:2]
        target = F.interpolate(future.flatten(0, 1), size=model.model_size, mode="area").view(b, f, 3, *model.model_size)
        last = F.interpolate(context[:, -1], size=model.model_size, mode="area")[:, None]
        pred = model.predict(context, actions)
        mse = ((pred - target) ** 2).mean(dim=(2, 3, 4)).sum(dim=0)
        copy = ((last - target) ** 2).mean(dim=(2, 3, 4)).sum(dim=0)
        sums = mse if sums is None else sums + mse
        base = copy if base is None else base + copy
        count += b
    return Evaluation((sums / count).numpy(), (base / count).numpy(), count)


def _max_future(data_dir: Path, context: int) -> int:
    from tactile_studio.data.episodes import read_meta

    return read_meta(data_dir).num_actions + 1 - context


def prediction_strip(truth: np.ndarray, predicted: np.ndarray, *, scale: int = 2, context: np.ndarray | None = None) -> np.ndarray:
    """Ground truth above prediction, as in the paper's Fig. 4 (for the training report's ``strip.png``;
    the studio's goal | now | predicted strip is :func:`tactile_studio.studio.strips.film_strip`).

    Args:
        truth: (T, 3, H, W) float in [0, 1].
        predicted: (T, 3, h, w) float in [0, 1]; shown at the truth's size.
        context: optional (C, 3, H, W) real frames shown first in both rows.

    Returns:
        RGB uint8 image (2 * H * scale + gap, n * W * scale, 3).
    """
    def tiles(frames):
        frames = torch.as_tensor(frames)
        up = F.interpolate(frames, size=truth.shape[-2:], mode="nearest") if frames.shape[-2:] != truth.shape[-2:] else frames
        row = (up.clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)  # (T, H, W, 3)
        return row

    top, bottom = tiles(truth), tiles(predicted)
    if context is not None:
        ctx = tiles(context)
        top, bottom = np.concatenate([ctx, top]), np.concatenate([ctx, bottom])
    sep = np.full((top.shape[1], 2, 3), 255, np.uint8)
    row = lambda frames: np.concatenate([np.concatenate([f, sep], axis=1) for f in frames], axis=1)  # noqa: E731
    img = np.concatenate([row(top), np.full((4, row(top).shape[1], 3), 255, np.uint8), row(bottom)], axis=0)
    return cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)


@torch.no_grad()
def strip_for_window(model: TactilePredictor, data_dir: Path, index: int = 0, *, split: str = "val",
                     seed: int = 0) -> np.ndarray:
    """The prediction strip (:func:`prediction_strip`) of one held-out window."""
    c = model.context_frames
    ds = TrainingWindows(data_dir, split=split, context=c, future=min(15, _max_future(data_dir, c)), seed=seed)
    item = ds[index % len(ds)]
    pred = model.predict(item["context"][None], item["actions"][None])[0]
    return prediction_strip(item["future"].numpy(), pred.numpy(), context=item["context"].numpy())


def write_report(model_dir: Path, data_dir: Path, final) -> dict:
    """After training: evaluate the checkpoint in ``model_dir`` on held-out episodes and write
    ``eval.json`` (per-step MSE vs copy-last) and ``strip.png`` (a prediction strip) beside it.

    Args:
        final: the training's last :class:`~tactile_studio.model.train.TrainProgress`.

    Returns:
        The report written to ``eval.json``.
    """
    import json

    from tactile_studio.fileio import atomic_write_bytes
    from tactile_studio.model.checkpoint import load_predictor

    model_dir, data_dir = Path(model_dir), Path(data_dir)
    model = load_predictor(model_dir)
    c = model.context_frames
    split = "val"
    if len(TrainingWindows(data_dir, split="val", context=c, future=min(15, _max_future(data_dir, c)))) == 0:
        split = "train"  # too few episodes to hold any out (one, say): say so rather than fail
    ev = evaluate(model, data_dir, split=split)
    write_png(model_dir / "strip.png", strip_for_window(model, data_dir, split=split))
    report = {"steps": final.step, "train_loss": final.loss, "val_loss": final.val_loss, "wall_s": final.elapsed_s,
              "per_step_mse": ev.per_step_mse.tolist(), "per_step_copy_last": ev.per_step_copy_last.tolist(),
              "ratio_last_step": ev.ratio_at(len(ev.per_step_mse)), "windows": ev.windows, "split": split}
    if split == "train":
        report["note"] = ("the dataset has too few episodes to hold one out, so these figures are on the training "
                          "episodes: they say nothing about held-out error; collect more episodes")
    atomic_write_bytes(model_dir / "eval.json", lambda f: f.write(json.dumps(report, indent=2).encode()))
    return report
