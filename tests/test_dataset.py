"""Training windows: shapes, alignment of frames and actions, the split by episode."""

import numpy as np
import pytest
import torch

from tactile_studio.data.collect import CollectConfig, collect
from tactile_studio.data.dataset import TrainingWindows, split_episodes
from tactile_studio.data.episodes import EpisodeStore
from tactile_studio.errors import ConfigError


@pytest.fixture(scope="module")
def ball_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ball")
    collect("sim:ball", root, CollectConfig(episodes=6, seed=0))
    return root


def test_windows_have_the_documented_shapes(ball_dataset):
    ds = TrainingWindows(ball_dataset, split="all", context=2, future=13)
    item = ds[0]
    assert item["context"].shape == (2, 3, 48, 64) and item["future"].shape == (13, 3, 48, 64)
    assert item["actions"].shape == (14, 3) and item["positions"].shape == (15, 3)
    assert item["context"].dtype == torch.float32 and 0.0 <= item["context"].min() and item["context"].max() <= 1.0
    assert len(ds) == 6 * (16 - 15 + 1)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["future"].shape == (4, 13, 3, 48, 64)


def test_windows_line_up_with_the_episode(ball_dataset):
    ds = TrainingWindows(ball_dataset, split="all", context=2, future=5)
    ep_index, start = ds._windows[3]
    ep = EpisodeStore(ball_dataset).read(ep_index)
    item = ds[3]
    assert np.allclose(item["context"][0].permute(1, 2, 0).numpy() * 255, ep.images[start])
    assert np.allclose(item["future"][-1].permute(1, 2, 0).numpy() * 255, ep.images[start + 6])
    assert np.allclose(item["actions"].numpy(), ep.actions[start:start + 6])


def test_split_is_by_episode_and_seeded(ball_dataset):
    train = TrainingWindows(ball_dataset, split="train", val_fraction=0.34, seed=1)
    val = TrainingWindows(ball_dataset, split="val", val_fraction=0.34, seed=1)
    assert set(train.episodes).isdisjoint(val.episodes)
    assert sorted(train.episodes + val.episodes) == list(range(6))
    assert len(val.episodes) == 2
    assert split_episodes(list(range(10)), 0.2, 3) == split_episodes(list(range(10)), 0.2, 3)


def test_bad_window_sizes_are_clear_errors(ball_dataset):
    with pytest.raises(ConfigError, match="do not fit"):
        TrainingWindows(ball_dataset, context=3, future=20)
    with pytest.raises(ConfigError, match="split"):
        TrainingWindows(ball_dataset, split="test")


def test_only_a_few_episodes_are_held_in_memory(ball_dataset):
    ds = TrainingWindows(ball_dataset, split="all", context=2, future=13, cache_episodes=2)
    for i in range(len(ds)):
        ds[i]
    assert len(ds._cache) <= 2
