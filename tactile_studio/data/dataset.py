"""Training windows as a torch ``Dataset``, split by episode, loaded lazily.

A window is ``context`` real frames followed by ``future`` frames to predict, with the
actions between them::

    context  (C, 3, H, W) float32 in [0, 1]   frames t .. t+C-1
    future   (F, 3, H, W) float32 in [0, 1]   frames t+C .. t+C+F-1
    actions  (C+F-1, 3)   float32, mm         actions[t .. t+C+F-2]: action k leads from frame k to k+1
    positions (C+F, 3)    float32, mm         stage position at each frame

Only episode files are read, one at a time, with a small per-process cache, so a dataset
larger than memory trains fine (each DataLoader worker keeps its own cache).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from tactile_studio.data.episodes import EpisodeStore, check_episode_file, episode_path, read_episode
from tactile_studio.errors import ConfigError, RecordingError


def split_episodes(indices: list[int], val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """A seeded train/validation split of episode indices (at least one of each when possible)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ConfigError(f"val_fraction must be in [0, 1), got {val_fraction}")
    order = np.random.default_rng(seed).permutation(np.asarray(indices, dtype=int))
    n_val = int(round(val_fraction * len(order)))
    if val_fraction > 0 and len(order) >= 2:
        n_val = min(max(n_val, 1), len(order) - 1)
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


class TrainingWindows(Dataset):
    """Windows of ``context + future`` frames from a dataset directory.

    Args:
        root: the dataset directory (with ``meta.json``).
        split: ``"train"``, ``"val"`` or ``"all"``.
        context: real frames given to the model (2 for ball and stick, 3 for the die).
        future: frames to predict.
        val_fraction: share of episodes held out for validation.
        seed: of the split.
        cache_episodes: episodes kept in memory per process.
    """

    def __init__(self, root: Path, *, split: str = "train", context: int = 2, future: int = 13,
                 val_fraction: float = 0.1, seed: int = 0, cache_episodes: int = 256):
        if split not in ("train", "val", "all"):
            raise ConfigError(f"split must be 'train', 'val' or 'all', got {split!r}")
        self.store = EpisodeStore(root)
        self.meta = self.store.meta
        self.context, self.future = int(context), int(future)
        length = self.context + self.future
        if self.context < 1 or self.future < 1 or length > self.meta.num_actions + 1:
            raise ConfigError(f"context {context} + future {future} frames do not fit episodes of "
                              f"{self.meta.num_actions + 1} frames")
        indices = self.store.indices()
        if not indices:
            raise RecordingError(f"{root} holds no episodes")
        check_episode_file(episode_path(self.store.root, indices[0]), self.meta)  # the manifest fits the files
        train, val = split_episodes(indices, val_fraction, seed)
        self.episodes = {"train": train, "val": val, "all": indices}[split]
        per_episode = self.meta.num_actions + 2 - length
        self._windows = [(ep, start) for ep in self.episodes for start in range(per_episode)]
        self._cache: OrderedDict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        self._cache_size = int(cache_episodes)

    def __len__(self) -> int:
        return len(self._windows)

    def _episode(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        hit = self._cache.get(index)
        if hit is not None:
            self._cache.move_to_end(index)
            return hit
        ep = read_episode(episode_path(self.store.root, index), self.meta)
        item = (ep.images, ep.actions, ep.positions)
        self._cache[index] = item
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return item

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        ep, start = self._windows[i]
        images, actions, positions = self._episode(ep)
        length = self.context + self.future
        frames = torch.from_numpy(images[start:start + length]).permute(0, 3, 1, 2).float() / 255.0  # (L, 3, H, W)
        return {
            "context": frames[: self.context],
            "future": frames[self.context:],
            "actions": torch.from_numpy(actions[start:start + length - 1].copy()),
            "positions": torch.from_numpy(positions[start:start + length].copy()),
        }

    def action_std_mm(self) -> np.ndarray:
        """(3,) per-axis standard deviation of the actions over these episodes (for normalising).

        RecordingError if it is not finite, or zero on an axis the manifest lets move (the
        actions are broken); an axis collected with a bound of 0 mm gets 1e-3 mm.
        """
        shown = self.episodes[:512]
        acts = np.concatenate([self._episode(ep)[1] for ep in shown]).astype(np.float64)  # (N, 3) mm
        with np.errstate(invalid="ignore", over="ignore"):  # non-finite input: refused just below
            std = acts.std(axis=0)
        moving = np.asarray(self.meta.action_bounds_mm) > 0
        if not np.isfinite(std).all() or (std[moving] < 1e-6).any():
            raise RecordingError(
                f"{self.store.root}: the actions of episodes {shown[0]}..{shown[-1]} have a per-axis std of "
                f"{std.tolist()} mm; it must be finite, and > 0 on every axis the manifest's action_bounds_mm "
                f"{list(self.meta.action_bounds_mm)} lets move: the episodes' actions are broken, recollect them")
        return std.clip(1e-3).astype(np.float32)
