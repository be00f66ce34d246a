"""The recordings format: round trip, validation, atomic writes."""

import json

import numpy as np
import pytest

from tactile_studio.data.episodes import (
    FORMAT_VERSION,
    DatasetMeta,
    Episode,
    EpisodeStore,
    check_episode_file,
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


@pytest.mark.parametrize("key, value, message", [
    ("num_actions", 1e9, r"num_actions must be an integer from 1 to 10000 \(actions per episode\), got 1000000000.0"),
    ("num_actions", 10**9, "num_actions must be an integer from 1 to 10000"),
    ("num_actions", 15.5, "num_actions must be an integer"),
    ("num_actions", "15", "num_actions must be an integer"),
    ("num_actions", True, "num_actions must be an integer"),
    ("num_actions", 0, "num_actions must be an integer from 1"),
    ("action_repeat", -3, "action_repeat must be an integer from 1"),
    ("seed", -1, "seed must be an integer from 0"),
    ("episodes", 2.5, "episodes must be an integer from 0"),
    ("image_size", [48], r"image_size must be \[height, width\] in pixels"),
    ("image_size", [48, 10**7], r"image_size must be \[height, width\] in pixels, each from 1 to 8192"),
    ("native_size", "big", "native_size must be"),
    ("action_bounds_mm", [6, 6, float("nan")], "action_bounds_mm must be 3 numbers from 0 to 1000"),
    ("action_bounds_mm", [6, 6, 1e30], "action_bounds_mm must be 3 numbers"),
    ("rig", "", "rig must be the rig spec"),
    ("task", 3, "task must be a task name"),
    ("extra", [], "extra must be a JSON object"),
])
def test_absurd_manifest_values_are_refused_on_reading(tmp_path, key, value, message):
    data = make_meta().to_json()
    data[key] = value
    (tmp_path / "meta.json").write_text(json.dumps(data))
    with pytest.raises(RecordingError, match=message) as err:
        read_meta(tmp_path)
    assert "meta.json" in str(err.value)


def test_a_manifest_missing_keys_names_them(tmp_path):
    data = make_meta().to_json()
    del data["num_actions"], data["seed"]
    (tmp_path / "meta.json").write_text(json.dumps(data))
    with pytest.raises(RecordingError, match="missing num_actions, seed"):
        read_meta(tmp_path)


def test_extra_and_unknown_manifest_keys_survive_a_rewrite(tmp_path):
    data = {**make_meta().to_json(), "extra": {"operator": "kim"}, "calibration": {"gain": 2}}
    (tmp_path / "meta.json").write_text(json.dumps(data))
    meta = read_meta(tmp_path)
    write_meta(tmp_path, meta)
    assert json.loads((tmp_path / "meta.json").read_text()) == data


@pytest.mark.parametrize("name, row, value, message", [
    ("actions", 2, np.nan, r"actions\[2\] is \[nan, .*actions must be finite and within \+-1000 mm per step"),
    ("actions", 0, 3e38, r"actions\[0\] is \[3.*e\+38, .*must be finite and within"),
    ("actions", 1, -np.inf, r"actions\[1\] is \[-inf"),
    ("positions", 3, np.nan, r"positions\[3\] is \[nan"),
    ("timestamps", 1, np.inf, r"timestamps\[1\] is inf; timestamps must be finite"),
])
def test_non_finite_or_absurd_values_are_refused_naming_the_file(tmp_path, name, row, value, message):
    arrays = make_episode().arrays()
    arrays[name] = arrays[name].copy()
    arrays[name][row] = value
    path = episode_path(tmp_path, 2)
    path.parent.mkdir(parents=True)
    np.savez(path, **arrays)
    for check in (lambda: read_episode(path, make_meta()), lambda: check_episode_file(path, make_meta())):
        with pytest.raises(RecordingError, match=message) as err:
            check()
        assert "ep_000002.npz" in str(err.value)
    with pytest.raises(RecordingError, match=message):  # and they are never written
        write_episode(tmp_path, 3, Episode(**{k: arrays.pop(k) for k in ("images", "actions", "positions",
                                                                            "timestamps", "contact")},
                                           optional=arrays), make_meta())
    assert not episode_path(tmp_path, 3).exists()


def test_the_quick_check_finds_truncation_and_bad_layout_but_only_full_finds_damaged_images(tmp_path):
    import zipfile

    meta = make_meta()
    good = write_episode(tmp_path, 0, make_episode(), meta)
    check_episode_file(good, meta)
    check_episode_file(good, meta, full=True)
    with pytest.raises(RecordingError, match="4 actions, the manifest says 5"):
        check_episode_file(good, make_meta(t=5))
    with pytest.raises(RecordingError, match=r"images has shape \(5, 48, 64, 3\), expected \(5, 96, 128, 3\)"):
        check_episode_file(good, DatasetMeta(**{**make_meta().__dict__, "image_size": (96, 128)}))
    data = good.read_bytes()
    cut = episode_path(tmp_path, 1)
    cut.write_bytes(data[: len(data) - 100])
    with pytest.raises(RecordingError, match="ep_000001.npz: unreadable or truncated"):
        check_episode_file(cut, meta)
    # One byte flipped in the middle of the compressed images.
    with zipfile.ZipFile(good) as zf:
        info = zf.getinfo("images.npy")
    raw = bytearray(data)
    name_len, extra_len = int.from_bytes(raw[info.header_offset + 26:info.header_offset + 28], "little"), \
        int.from_bytes(raw[info.header_offset + 28:info.header_offset + 30], "little")
    raw[info.header_offset + 30 + name_len + extra_len + info.compress_size // 2] ^= 0xFF
    damaged = episode_path(tmp_path, 2)
    damaged.write_bytes(bytes(raw))
    check_episode_file(damaged, meta)  # the quick check reads only the images' header
    with pytest.raises(RecordingError, match="ep_000002.npz: unreadable or truncated"):
        check_episode_file(damaged, meta, full=True)
