"""Building blocks of the predictor: recurrent cells and the image transformations.

Future frames are made by transforming earlier ones, as in SAVP / CDNA: the previous frame
is moved (by a flow field or by CDNA kernels), then composited by softmax masks with the
first frame and a generated image.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ConvLSTMCell(nn.Module):
    """A convolutional LSTM cell. State ``(h, c)``, each (B, hidden, H, W)."""

    def __init__(self, in_channels: int, hidden: int, kernel: int):
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Conv2d(in_channels + hidden, 4 * hidden, kernel, padding=kernel // 2)

    def forward(self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None):
        if state is None:
            zeros = x.new_zeros(x.shape[0], self.hidden, x.shape[2], x.shape[3])
            state = (zeros, zeros)
        h, c = state
        i, f, o, g = self.gates(torch.cat([x, h], dim=1)).chunk(4, dim=1)  # each (B, hidden, H, W)
        c = torch.sigmoid(f + 1.0) * c + torch.sigmoid(i) * torch.tanh(g)  # +1: remember by default
        h = torch.sigmoid(o) * torch.tanh(c)
        return h, (h, c)


def base_grid(h: int, w: int, device, dtype) -> torch.Tensor:
    """(1, H, W, 2) sampling grid of the identity, in grid_sample's [-1, 1] coordinates."""
    ys = torch.linspace(-1 + 1 / h, 1 - 1 / h, h, device=device, dtype=dtype)
    xs = torch.linspace(-1 + 1 / w, 1 - 1 / w, w, device=device, dtype=dtype)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], dim=-1)[None]


def warp(image: torch.Tensor, flow_px: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Backward-warp ``image`` (B, C, H, W) by ``flow_px`` (B, 2, H, W): out(p) = image(p + flow(p))."""
    _, _, h, w = image.shape
    scale = torch.tensor([2.0 / w, 2.0 / h], device=image.device, dtype=image.dtype)
    offset = flow_px.permute(0, 2, 3, 1) * scale  # (B, H, W, 2)
    return F.grid_sample(image, grid + offset, mode="bilinear", padding_mode="border", align_corners=False)


def apply_cdna(image: torch.Tensor, kernels: torch.Tensor) -> torch.Tensor:
    """Convolve ``image`` (B, C, H, W) with per-sample normalised kernels (B, K, k, k).

    Returns (B, K, C, H, W): the K transformed copies of the image (CDNA, Finn et al. 2016).
    """
    b, c, h, w = image.shape
    k = kernels.shape[1]
    size = kernels.shape[-1]
    # Grouped convolution: one group per (sample, channel), K kernels per group.
    weight = kernels[:, :, None].expand(b, k, c, size, size).permute(0, 2, 1, 3, 4)  # (B, C, K, s, s)
    weight = weight.reshape(b * c * k, 1, size, size)
    out = F.conv2d(image.reshape(1, b * c, h, w), weight, padding=size // 2, groups=b * c)  # (1, B*C*K, H, W)
    return out.reshape(b, c, k, h, w).permute(0, 2, 1, 3, 4)


def composite(candidates: torch.Tensor, mask_logits: torch.Tensor) -> torch.Tensor:
    """Blend candidates (B, M, C, H, W) with softmax masks from ``mask_logits`` (B, M, H, W)."""
    masks = torch.softmax(mask_logits, dim=1)[:, :, None]  # (B, M, 1, H, W)
    return (masks * candidates).sum(dim=1)
