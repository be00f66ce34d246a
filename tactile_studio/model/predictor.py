"""The action-conditioned tactile video predictor: ``I_hat_{1:T} = g(a_{1:T}, I_0)``.

Two cores, chosen by :class:`PredictorConfig` (a variant is a config entry):

- ``convlstm`` (config ``paper``): the authors' deterministic SAVP: a conv-LSTM encoder /
  decoder (32/64/128 channels, 5x5) at 48x64 that re-encodes every frame it predicts, with
  4 CDNA kernels of 5x5 plus masks over the moved previous frame, the first frame and a
  generated image. Roughly 2 GFLOPs per frame: it wants a GPU for planning.
- ``latent`` (config ``fast``, the default): built for a 2-core CPU. The context frames are
  encoded once into a vector state; the future is a GRU over the actions, and each state
  is decoded by linear layers into a flow field and masks (at 6x8, upsampled) and a
  generated image at 24x32; the frame is the previous one warped by the flow, composited
  with the last real frame and the generated image. Config ``sharp`` instead warps the last
  real frame by a cumulative flow at every step (one resampling instead of one per step, so
  the imprint's detail survives the horizon; nothing is fed back). Planning shares the one context encoding
  across all samples and decodes all time steps of all samples in one batch.

Both predict images at ``model_size``; the planner's cost is computed there. Images are
float in [0, 1] shaped ``(B, T, 3, H, W)``, actions are in mm (normalised inside by the
training data's per-axis std).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tactile_studio.model.layers import ConvLSTMCell, apply_cdna, base_grid, composite


@dataclass(frozen=True)
class PredictorConfig:
    """Sizes of a predictor. See :data:`CONFIGS` for the shipped ones."""

    name: str = "fast"
    core: str = "latent"  # "latent" (CPU) or "convlstm" (the paper's SAVP)
    image_size: tuple[int, int] = (48, 64)  # (H, W) of the frames it is given, as in the paper
    model_size: tuple[int, int] = (24, 32)  # (H, W) it predicts at (area-downsampled targets)
    context: int = 2  # real frames first: 2 for ball and stick, 3 for the die (authors' configs)
    channels: tuple[int, ...] = (16, 32, 64)  # encoder levels, each a stride-2 conv
    hidden: int = 256  # latent core: size of the recurrent state
    action_embed: int = 64  # latent core
    flow_grid: tuple[int, int] = (6, 8)  # latent core: resolution of the flow and mask fields
    max_flow_px: float = 6.0  # latent core: per-step motion bound, model pixels
    # Latent core: each predicted frame is the last *real* frame warped by a predicted
    # cumulative flow (one resampling), not the previous prediction warped again (one
    # resampling per step, which alone blurs the die's numeral away within a few steps:
    # benchmarks/die_model_study.py). No frame is fed back, so all steps decode at once.
    sharp_warp: bool = False
    max_cumulative_flow_px: float = 12.0  # latent core with sharp_warp: total motion bound, model pixels
    kernel: int = 5  # convlstm core: conv-LSTM kernel
    cdna_kernels: int = 4  # convlstm core
    cdna_size: int = 5
    action_dim: int = 3

    def __post_init__(self) -> None:
        if self.core not in ("latent", "convlstm"):
            raise ValueError(f"PredictorConfig.core must be 'latent' or 'convlstm', got {self.core!r}")
        if self.context < 1:
            raise ValueError(f"PredictorConfig.context must be >= 1, got {self.context}")
        for name in ("image_size", "model_size"):
            h, w = getattr(self, name)
            if h % 8 or w % 8:
                raise ValueError(f"PredictorConfig.{name} must be multiples of 8, got {(h, w)}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> PredictorConfig:
        fields = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**fields)


CONFIGS = {
    "fast": PredictorConfig(),
    "paper": PredictorConfig(name="paper", core="convlstm", model_size=(48, 64), channels=(32, 64, 128), kernel=5),
    # For tests: the fast design at a size that trains in seconds.
    "tiny": PredictorConfig(name="tiny", channels=(4, 8, 8), hidden=32, action_embed=8),
    # fast, warping the last real frame by a cumulative flow (issue 16: the die's predictions blur).
    "sharp": PredictorConfig(name="sharp", sharp_warp=True),
    # fast, predicting at the recorded 48x64 (issue 26: at 24x32 even the true frames show the
    # die's new face to the study's reader only a third of the time, at 48x64 0.71).
    "full": PredictorConfig(name="full", model_size=(48, 64)),
}


def config_for(name: str, *, context: int | None = None) -> PredictorConfig:
    """A shipped config by name, optionally with another number of context frames."""
    if name not in CONFIGS:
        raise ValueError(f"unknown predictor config {name!r}; choose one of {', '.join(CONFIGS)}")
    cfg = CONFIGS[name]
    return cfg if context is None else replace(cfg, context=context)


def _down(frames: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Area-downsample (N, 3, H, W) to ``size``."""
    if tuple(frames.shape[-2:]) == tuple(size):
        return frames
    return F.interpolate(frames, size=size, mode="area")


class _LatentCore(nn.Module):
    """Vector state; GRU over actions; linear decoders of flow, masks and a generated image."""

    def __init__(self, cfg: PredictorConfig):
        super().__init__()
        self.cfg = cfg
        layers, c_in = [], 3
        for c in cfg.channels:
            layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), nn.LeakyReLU(0.2)]
            c_in = c
        self.encoder = nn.Sequential(*layers, nn.Flatten())
        h, w = cfg.model_size
        shrink = 2 ** len(cfg.channels)
        enc_dim = c_in * (h // shrink) * (w // shrink)
        self.frame_embed = nn.Linear(enc_dim, cfg.hidden)
        self.init = nn.Linear(cfg.context * cfg.hidden + (cfg.context - 1) * cfg.action_dim, cfg.hidden)
        self.action_embed = nn.Sequential(nn.Linear(cfg.action_dim, cfg.action_embed), nn.LeakyReLU(0.2))
        self.gru = nn.GRUCell(cfg.action_embed, cfg.hidden)
        gh, gw = cfg.flow_grid
        self.fields = nn.Linear(cfg.hidden, 5 * gh * gw)  # 2 flow + 3 mask logits
        self.generated = nn.Linear(cfg.hidden, 3 * h * w)
        # Bilinear upsampling of the (gh, gw) fields to (h, w), as a fixed matrix (gh*gw, h*w).
        eye = torch.eye(gh * gw).view(gh * gw, 1, gh, gw)
        up = F.interpolate(eye, size=(h, w), mode="bilinear", align_corners=False).view(gh * gw, h * w)
        self.register_buffer("upsample", up, persistent=False)
        nn.init.zeros_(self.fields.weight)
        nn.init.zeros_(self.fields.bias)
        with torch.no_grad():
            self.fields.bias.view(5, gh * gw)[2] = 2.0  # start by copying the moved previous frame

    def encode(self, context: torch.Tensor, past: torch.Tensor) -> dict:
        """context (B, C, 3, h, w) at model size, past (B, C-1, 3) normalised -> state."""
        b, c = context.shape[:2]
        emb = torch.tanh(self.frame_embed(self.encoder(context.flatten(0, 1))))  # (B*C, hidden)
        x = torch.cat([emb.view(b, c * self.cfg.hidden), past.flatten(1)], dim=1)
        return {"h": torch.tanh(self.init(x)), "last": context[:, -1]}

    def rollout(self, state: dict, actions: torch.Tensor, teacher: torch.Tensor | None, teacher_prob: float):
        cfg = self.cfg
        b, t = actions.shape[:2]
        h = state["h"].expand(b, -1)
        last = state["last"].expand(b, -1, -1, -1)  # (B, 3, h, w)
        emb = self.action_embed(actions)  # (B, T, E)
        hs = []
        for k in range(t):
            h = self.gru(emb[:, k], h)
            hs.append(h)
        # Decode every step of every sample in one batch, time-major so that each step's
        # slice is contiguous: (T*B, hidden).
        hs = torch.stack(hs, dim=0).flatten(0, 1)
        mh, mw = cfg.model_size
        fields = self.fields(hs).view(t * b * 5, -1) @ self.upsample  # bilinear 6x8 -> h x w as one GEMM
        fields = fields.view(t, b, 5, mh, mw)
        masks = torch.softmax(fields[:, :, 2:], dim=2)  # (T, B, 3, h, w): moved, last real, generated
        gen = torch.sigmoid(self.generated(hs)).view(t, b, 3, mh, mw)
        # The last-real-frame and generated terms of the composite do not depend on the previous
        # frame: blend them for all steps at once; only the warp stays in the loop.
        still = masks[:, :, 1:2] * last + masks[:, :, 2:3] * gen  # (T, B, 3, h, w)
        moved_weight = masks[:, :, 0:1].contiguous()
        bound = cfg.max_cumulative_flow_px if cfg.sharp_warp else cfg.max_flow_px
        flow = bound * torch.tanh(fields[:, :, :2] / bound)  # (T, B, 2, h, w) px
        scale = torch.tensor([2.0 / mw, 2.0 / mh], device=actions.device, dtype=actions.dtype)
        grids = (flow.permute(0, 1, 3, 4, 2) * scale + base_grid(mh, mw, actions.device, actions.dtype))
        if cfg.sharp_warp:  # the last real frame moved by the motion since it, every step at once
            moved = F.grid_sample(last[None].expand(t, -1, -1, -1, -1).flatten(0, 1), grids.flatten(0, 1),
                                  mode="bilinear", padding_mode="border", align_corners=False)
            return torch.addcmul(still, moved_weight, moved.view(t, b, 3, mh, mw)).transpose(0, 1)
        prev, out = last, []
        for k in range(t):
            if teacher is not None and k > 0 and teacher_prob > 0:
                use_truth = (torch.rand(b, 1, 1, 1, device=actions.device) < teacher_prob).to(prev.dtype)
                prev = use_truth * teacher[:, k - 1] + (1 - use_truth) * prev
            moved = F.grid_sample(prev, grids[k], mode="bilinear", padding_mode="border", align_corners=False)
            prev = torch.addcmul(still[k], moved_weight[k], moved)
            out.append(prev)
        return torch.stack(out, dim=1)


class _ConvLSTMCore(nn.Module):
    """The deterministic SAVP: conv-LSTM encoder/decoder, CDNA kernels, masks; re-encodes each frame."""

    def __init__(self, cfg: PredictorConfig):
        super().__init__()
        self.cfg = cfg
        c0, c1, c2 = cfg.channels
        k, a = cfg.kernel, cfg.action_dim
        self.down = nn.ModuleList([nn.Conv2d(3, c0, k, 2, k // 2), nn.Conv2d(c0, c1, k, 2, k // 2),
                                   nn.Conv2d(c1, c2, k, 2, k // 2)])
        self.enc_cells = nn.ModuleList([ConvLSTMCell(c0, c0, k), ConvLSTMCell(c1, c1, k),
                                        ConvLSTMCell(c2 + a, c2, k)])
        self.dec_cells = nn.ModuleList([ConvLSTMCell(c2 + c1, c1, k), ConvLSTMCell(c1 + c0, c0, k)])
        self.head = nn.Conv2d(c0, 3 + cfg.cdna_kernels + 2, 3, padding=1)  # generated image + mask logits
        h, w = cfg.model_size
        self.kernels = nn.Linear(c2 * (h // 8) * (w // 8), cfg.cdna_kernels * cfg.cdna_size**2)

    def _step(self, image: torch.Tensor, action: torch.Tensor, first: torch.Tensor, cells: list):
        act = nn.functional.leaky_relu
        x, skips, new = image, [], []
        for i, (down, cell) in enumerate(zip(self.down, self.enc_cells, strict=True)):
            x = act(down(x), 0.2)
            if i == 2:
                x = torch.cat([x, action[:, :, None, None].expand(-1, -1, *x.shape[-2:])], dim=1)
            x, s = cell(x, cells[i])
            new.append(s)
            skips.append(x)
        bottleneck = x
        for j, cell in enumerate(self.dec_cells):
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            x, s = cell(torch.cat([x, skips[1 - j]], dim=1), cells[3 + j])
            new.append(s)
        out = self.head(F.interpolate(x, scale_factor=2, mode="nearest"))
        gen, mask_logits = torch.sigmoid(out[:, :3]), out[:, 3:]
        size = self.cfg.cdna_size
        kernels = F.relu(self.kernels(bottleneck.flatten(1))).view(-1, self.cfg.cdna_kernels, size * size) + 1e-6
        kernels = (kernels / kernels.sum(dim=-1, keepdim=True)).view(-1, self.cfg.cdna_kernels, size, size)
        moved = apply_cdna(image, kernels)  # (B, K, 3, H, W)
        candidates = torch.cat([moved, first[:, None], gen[:, None]], dim=1)
        return composite(candidates, mask_logits), new

    def encode(self, context: torch.Tensor, past: torch.Tensor) -> dict:
        first = context[:, -1]
        cells: list = [None] * 5
        for i in range(context.shape[1] - 1):
            _, cells = self._step(context[:, i], past[:, i], first, cells)
        return {"cells": cells, "last": context[:, -1], "first": first}

    def rollout(self, state: dict, actions: torch.Tensor, teacher: torch.Tensor | None, teacher_prob: float):
        b, t = actions.shape[:2]

        def grow(x):
            return None if x is None else x.expand(b, *x.shape[1:])

        cells = [None if s is None else (grow(s[0]), grow(s[1])) for s in state["cells"]]
        image, first = grow(state["last"]), grow(state["first"])
        out = []
        for k in range(t):
            if teacher is not None and k > 0 and teacher_prob > 0:
                use_truth = (torch.rand(b, 1, 1, 1, device=actions.device) < teacher_prob).to(image.dtype)
                image = use_truth * teacher[:, k - 1] + (1 - use_truth) * image
            image, cells = self._step(image, actions[:, k], first, cells)
            out.append(image)
        return torch.stack(out, dim=1)


class TactilePredictor(nn.Module):
    """Predicts future tactile frames from context frames and actions (mm).

    Args:
        config: the sizes.
        action_std_mm: (3,) per-axis std of the training actions; actions are divided by it.
        action_bounds_mm: (3,) +- bounds of the collection's actions (for the planner).
        task: the task it was trained on, where known.
    """

    def __init__(self, config: PredictorConfig, *, action_std_mm=(1.0, 1.0, 1.0),
                 action_bounds_mm=(6.0, 6.0, 0.5), task: str | None = None):
        super().__init__()
        self.config = config
        self.task = task
        std = np.asarray(action_std_mm, np.float32)
        bounds = np.asarray(action_bounds_mm, dtype=np.float32)
        if std.shape != (3,) or not (np.isfinite(std).all() and (std > 0).all()):
            raise ValueError(f"action_std_mm must be 3 finite numbers > 0 (mm), got {std.tolist()}")
        if bounds.shape != (3,) or not (np.isfinite(bounds).all() and (bounds >= 0).all()):
            raise ValueError(f"action_bounds_mm must be 3 finite numbers >= 0 (mm), got {bounds.tolist()}")
        self.register_buffer("action_std", torch.as_tensor(std))
        self.action_bounds_mm = bounds
        self.core = _LatentCore(config) if config.core == "latent" else _ConvLSTMCore(config)

    @property
    def context_frames(self) -> int:
        return self.config.context

    @property
    def model_size(self) -> tuple[int, int]:
        return tuple(self.config.model_size)

    @property
    def action_std_mm(self) -> np.ndarray:
        return self.action_std.detach().cpu().numpy()

    def to_model_images(self, images) -> torch.Tensor:
        """RGB uint8 (N, H, W, 3) (numpy or tensor) or float (N, 3, H, W) -> float (N, 3, h, w) in [0, 1]."""
        x = torch.as_tensor(np.asarray(images) if not torch.is_tensor(images) else images)
        if x.dtype == torch.uint8:
            x = x.permute(0, 3, 1, 2).float() / 255.0
        return _down(x.to(self.action_std.device, torch.float32), self.model_size)

    def _normalise(self, actions_mm: torch.Tensor) -> torch.Tensor:
        return actions_mm / self.action_std

    def encode_context(self, context: torch.Tensor, past_actions_mm: torch.Tensor) -> dict:
        """context (B, C, 3, H, W) in [0, 1]; past_actions_mm (B, C-1, 3) -> an opaque state."""
        b, c = context.shape[:2]
        if c != self.config.context:
            raise ValueError(f"this model takes {self.config.context} context frames, got {c}")
        frames = _down(context.flatten(0, 1), self.model_size).view(b, c, 3, *self.model_size)
        return self.core.encode(frames, self._normalise(past_actions_mm))

    def rollout(self, state: dict, actions_mm: torch.Tensor, *, teacher: torch.Tensor | None = None,
                teacher_prob: float = 0.0) -> torch.Tensor:
        """actions_mm (B, T, 3) -> predicted frames (B, T, 3, h, w); a batch-1 state is shared by all B.

        ``teacher`` (B, T, 3, h, w), the true frames, is fed back instead of the predicted
        previous frame with probability ``teacher_prob`` (scheduled sampling, training only).
        """
        return self.core.rollout(state, self._normalise(actions_mm), teacher, teacher_prob)

    def predict(self, context: torch.Tensor, actions_mm: torch.Tensor, **kwargs) -> torch.Tensor:
        """context (B, C, 3, H, W); actions_mm (B, C-1+T, 3) -> (B, T, 3, h, w).

        ``actions_mm[:, :C-1]`` are the actions between the context frames; the rest lead
        from the last context frame to each predicted frame.
        """
        c = self.config.context
        state = self.encode_context(context, actions_mm[:, : c - 1])
        return self.rollout(state, actions_mm[:, c - 1:], **kwargs)

    def forward(self, context: torch.Tensor, actions_mm: torch.Tensor, **kwargs) -> torch.Tensor:
        return self.predict(context, actions_mm, **kwargs)
