"""A fake action-conditioned predictor with the interface of ``tactile_studio.model``.

It predicts by sliding the last context frame: on the ball task the contact moves opposite
to the sensor at half its speed (the ball rolls under the gel), which is what the real
model has to learn. That is enough for tactile MPC on sim:ball to make progress, so the
controller, the runner and the benchmark can be tested without a trained network.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

FIELD_MM = (24.0, 32.0)  # the simulated gel's field of view (H, W): 240x320 px at 0.1 mm


class ShiftPredictor:
    """Predict future frames by translating the newest context frame.

    Args:
        task: reported as ``predictor.task``.
        context_frames: C.
        model_size: (h, w) of the predicted frames (and of the planner's cost).
        contact_per_sensor: how far the contact moves in the sensor frame per mm of sensor
            motion (ball: -0.5, opposite at half speed).
        background: the sensor's no-contact frame (RGB uint8, any size): only the difference
            to it slides (the gel's shading stays put); None slides the whole frame.
    """

    def __init__(self, *, task: str = "ball", context_frames: int = 2, model_size: tuple[int, int] = (24, 32),
                 contact_per_sensor: float = -0.5, background: np.ndarray | None = None):
        self.task = task
        self.context_frames = context_frames
        self.model_size = model_size
        self.action_std_mm = np.array([3.5, 3.5, 0.3])  # about uniform(+-6) and uniform(+-0.5)
        self.action_bounds_mm = np.array([6.0, 6.0, 0.5])
        self.contact_per_sensor = contact_per_sensor
        self.rollout_calls = 0
        self.background = None if background is None else self.to_model_images(np.asarray(background)[None])

    def to_model_images(self, images: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 RGB -> (N, 3, h, w) float32 in [0, 1]."""
        h, w = self.model_size
        out = [cv2.resize(np.asarray(im), (w, h), interpolation=cv2.INTER_AREA) for im in images]
        return torch.from_numpy(np.stack(out).astype(np.float32) / 255.0).permute(0, 3, 1, 2)

    def encode_context(self, context: torch.Tensor, past_actions: torch.Tensor) -> torch.Tensor:
        """context (1, C, 3, 48, 64), past_actions (1, C-1, 3) -> the state: the last frame (1, 3, h, w)
        at the model size (minus the background, where one is given)."""
        assert context.shape[1] == self.context_frames and past_actions.shape[1] == self.context_frames - 1
        last = F.interpolate(context[:, -1], size=self.model_size, mode="area")
        return last if self.background is None else last - self.background

    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """state (1, 3, h, w), actions (B, T, 3) mm -> (B, T, 3, h, w): frame k follows action k."""
        self.rollout_calls += 1
        b, t, _ = actions.shape
        h, w = self.model_size
        mm_per_px = FIELD_MM[1] / w
        disp_mm = self.contact_per_sensor * torch.cumsum(actions[..., :2], dim=1)  # (B, T, 2) contact motion
        dcol = disp_mm[..., 0] / mm_per_px  # columns grow with +x
        drow = -disp_mm[..., 1] / mm_per_px  # rows grow with -y
        theta = torch.zeros(b * t, 2, 3)
        theta[:, 0, 0] = theta[:, 1, 1] = 1.0
        theta[:, 0, 2] = (-2.0 * dcol / w).reshape(-1)  # sample from where the content came from
        theta[:, 1, 2] = (-2.0 * drow / h).reshape(-1)
        grid = F.affine_grid(theta, (b * t, 3, h, w), align_corners=False)
        src = state.expand(b * t, -1, -1, -1)
        pad = "border" if self.background is None else "zeros"
        out = F.grid_sample(src, grid, mode="bilinear", padding_mode=pad, align_corners=False)
        out = out.reshape(b, t, 3, h, w)
        return out if self.background is None else (out + self.background).clamp(0.0, 1.0)

    def predict(self, context: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """context (B, C, 3, 48, 64), actions (B, C-1+T, 3) -> (B, T, 3, h, w)."""
        c = self.context_frames
        outs = [self.rollout(self.encode_context(context[i:i + 1], actions[i:i + 1, :c - 1]),
                             actions[i:i + 1, c - 1:]) for i in range(context.shape[0])]
        return torch.cat(outs)
