"""The recordings format: round trip, validation, atomic writes."""

import json

import numpy as np
import pytest

from tactile_studio.data.episodes import (
    FORMAT_VERSION,
    DatasetMeta,
    Episode,
    EpisodeStore,
    episode_indices,
    episode_path,
    read_episode,
    read_meta,
    write_episode,
    write_meta,
)
from tactile_studio.errors import RecordingError


def make_episode(t=4, rng=None):
    rng = rng or np.random.default_rng(0)
    return Episode(
        images=rng.integers(0, 256, (t + 1, 48, 64, 3), dtype=np.uint8),
        actions=rng.normal(size=(t, 3)).astype(np.float32),
        positions=rng.normal(size=(t + 1, 3)).astype(np.float32),
        timestamps=np.arange(t + 1, dtype=np.float64) * 0.6,
        contact=np.ones(t + 1, dtype=bool),
        optional={"force": np.full(t + 1, 1.5, np.float32),
                  "truth_centroid": np.full((t + 1, 2), np.nan, np.float32)},
    )


def make_meta(t=4):
    return DatasetMeta(rig="sim:ball", task="ball", image_size=(48, 64), native_size=None, action_repeat=3,
                       action_bounds_mm=(6.0, 6.0, 0.5), num_actions=t, seed=0)


def test_round_trip(tmp_path):
    meta = make_meta()
    write_meta(tmp_path, meta)
    ep = make_episode()
    write_episode(tmp_path, 7, ep, meta)
    back = EpisodeStore(tmp_path).read(7)
    for name, arr in ep.arrays().items():
        got = back.arrays()[name]
        assert got.dtype == arr.dtype and np.array_equal(got, arr, equal_nan=True), name
    assert read_meta(tmp_path) == meta
    assert episode_indices(tmp_path) == [7]


def test_truncated_file_is_a_clear_error(tmp_path):
    meta = make_meta()
    path = write_episode(tmp_path, 0, make_episode(), meta)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match=r"ep_000000\.npz.*(unreadable|truncated)"):
        read_episode(path, meta)


def test_garbage_file_is_a_clear_error(tmp_path):
    path = episode_path(tmp_path, 3)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"this is not an npz file")
    with pytest.raises(RecordingError, match="ep_000003"):
        read_episode(path)


@pytest.mark.parametrize("breakage, message", [
    (lambda a: a.pop("actions"), "'actions' is missing"),
    (lambda a: a.__setitem__("images", a["images"].astype(np.float32)), "images has dtype float32"),
    (lambda a: a.__setitem__("positions", a["positions"][:-1]), "positions has shape"),
    (lambda a: a.__setitem__("images", a["images"][:, :40]), "images has shape"),
    (lambda a: a.__setitem__("mystery", np.zeros(3)), "unknown arrays"),
])
def test_malformed_episodes_name_the_file_and_the_problem(tmp_path, breakage, message):
    arrays = make_episode().arrays()
    breakage(arrays)
    path = episode_path(tmp_path, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    with pytest.raises(RecordingError, match=message) as err:
        read_episode(path, make_meta())
    assert "ep_000001.npz" in str(err.value)


def test_episode_length_must_match_the_manifest(tmp_path):
    path = write_episode(tmp_path, 0, make_episode(t=5))
    with pytest.raises(RecordingError, match="5 actions, the manifest says 4"):
        read_episode(path, make_meta(t=4))


def test_manifest_errors(tmp_path):
    with pytest.raises(RecordingError, match="meta.json is missing"):
        read_meta(tmp_path)
    (tmp_path / "meta.json").write_text("{not json")
    with pytest.raises(RecordingError, match="not valid JSON"):
        read_meta(tmp_path)
    data = make_meta().to_json()
    data["format_version"] = FORMAT_VERSION + 1
    (tmp_path / "meta.json").write_text(json.dumps(data))
    with pytest.raises(RecordingError, match="format version"):
        read_meta(tmp_path)


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    meta = make_meta()
    path = write_episode(tmp_path, 0, make_episode(), meta)
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError):
        write_episode(tmp_path, 0, make_episode(rng=np.random.default_rng(1)), meta)
    assert path.read_bytes() == before
    assert list(path.parent.glob(".*")) == []
