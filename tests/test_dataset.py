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


def copy_dataset(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def edit_meta(root, **changes):
    import json

    data = json.loads((root / "meta.json").read_text())
    data.update(changes)
    (root / "meta.json").write_text(json.dumps(data))


def test_an_absurd_manifest_is_refused_before_anything_is_allocated(ball_dataset, tmp_path):
    from tactile_studio.errors import RecordingError
    from tactile_studio.model.train import TrainConfig, train

    root = copy_dataset(ball_dataset, tmp_path / "d")
    edit_meta(root, num_actions=10**5)
    with pytest.raises(RecordingError, match="meta.json: num_actions must be an integer from 1 to 10000"):
        TrainingWindows(root)
    edit_meta(root, num_actions=1e9)
    with pytest.raises(RecordingError, match="num_actions must be an integer"):
        train(root, tmp_path / "m", TrainConfig(config="tiny", steps=1, val_every=1))


def test_a_manifest_that_disagrees_with_the_files_is_refused_at_once(ball_dataset, tmp_path):
    from tactile_studio.errors import RecordingError

    root = copy_dataset(ball_dataset, tmp_path / "d")
    edit_meta(root, num_actions=20)
    with pytest.raises(RecordingError, match="ep_000000.npz: 15 actions, the manifest says 20"):
        TrainingWindows(root, context=2, future=13)
    edit_meta(root, num_actions=15, image_size=[96, 128])
    with pytest.raises(RecordingError, match="images has shape \\(16, 48, 64, 3\\), expected \\(16, 96, 128, 3\\)"):
        TrainingWindows(root, context=2, future=13)


def test_nan_actions_never_reach_the_normalisation(ball_dataset, tmp_path):
    from tactile_studio.data.episodes import episode_path
    from tactile_studio.errors import RecordingError
    from tactile_studio.model.train import TrainConfig, train

    root = copy_dataset(ball_dataset, tmp_path / "d")
    path = episode_path(root, 3)
    with np.load(path) as data:
        arrays = dict(data)
    arrays["actions"][5, 1] = np.nan
    np.savez_compressed(path, **arrays)
    with pytest.raises(RecordingError, match=r"ep_000003.npz: actions\[5\] is \[.*nan"):
        train(root, tmp_path / "m", TrainConfig(config="tiny", steps=1, val_every=1, val_fraction=0.0))
    assert not (tmp_path / "m" / "model.pt").exists()


def test_the_action_normalisation_refuses_non_finite_or_zero_spread(ball_dataset):
    from tactile_studio.errors import RecordingError

    ds = TrainingWindows(ball_dataset, split="all", context=2, future=13)
    std = ds.action_std_mm()
    assert std.shape == (3,) and np.isfinite(std).all() and (std > 0).all()
    for broken in (np.nan, np.inf):  # as if an episode had slipped past the file checks
        ds = TrainingWindows(ball_dataset, split="all", context=2, future=13)
        images, actions, positions = ds._episode(0)
        actions = actions.copy()
        actions[0, 0] = broken
        ds._cache[0] = (images, actions, positions)
        with pytest.raises(RecordingError, match="per-axis std of .* it must be finite"):
            ds.action_std_mm()
    ds = TrainingWindows(ball_dataset, split="all", context=2, future=13)
    for ep in ds.episodes:  # every z action the same although the manifest allows +-0.5 mm
        images, actions, positions = ds._episode(ep)
        ds._cache[ep] = (images, np.concatenate([actions[:, :2], np.zeros((len(actions), 1), np.float32)], 1),
                         positions)
    with pytest.raises(RecordingError, match="> 0 on every axis the manifest's action_bounds_mm"):
        ds.action_std_mm()
