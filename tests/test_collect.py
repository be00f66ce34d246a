"""Autonomous collection on the simulated rig: protocol, determinism, kill -9 and resume."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tactile_studio.data.collect import CollectConfig, collect
from tactile_studio.data.episodes import EpisodeStore, contact_report, episode_indices, leaves_and_returns, read_episode
from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.tasks import task_spec


def arrays_of(root):
    store = EpisodeStore(root)
    return {i: store.read(i).arrays() for i in store.indices()}


def assert_same_datasets(a, b):
    assert a.keys() == b.keys()
    for i in a:
        assert a[i].keys() == b[i].keys()
        for name in a[i]:
            assert np.array_equal(a[i][name], b[i][name], equal_nan=True), (i, name)


@pytest.mark.parametrize("task, steps", [("ball", 15), ("stick", 15), ("die", 18)])
def test_protocol_on_each_task(tmp_path, task, steps):
    cfg = CollectConfig(episodes=2, seed=3)
    final = collect(f"sim:{task}", tmp_path, cfg)
    assert final.done == 2
    store = EpisodeStore(tmp_path)
    assert store.meta.num_actions == steps and store.meta.action_repeat == 3 and store.meta.episodes == 2
    for i in store.indices():
        ep = store.read(i)
        assert ep.images.shape == (steps + 1, 48, 64, 3)
        # Each random action is held for action_repeat steps (unless the travel box clipped it).
        assert np.all(np.abs(ep.actions[:, :2]) <= 6.0 + 1e-5)
        # z keeps to the task's bound (the guard's back-off adds at most the gel's travel), and
        # to the window: never above the ceiling over first contact (the first frame is pressed
        # 0.3-1.0 mm past it), never below its floor.
        spec, window = task_spec(task), cfg.for_task(task)
        assert np.all(np.abs(ep.actions[:, 2]) <= spec.action_z_mm + 3.0 + 1e-5)
        assert np.all(ep.positions[:, 2] <= ep.positions[0, 2] + cfg.press_depth_mm[1] + window.ceiling_mm + 1e-4)
        assert np.all(ep.positions[:, 2] >= ep.positions[0, 2] + cfg.press_depth_mm[0] - window.max_depth_mm - 1e-4)
        assert np.all(ep.optional["force"] <= cfg.max_force_n + 1e-5)
        assert np.allclose(np.diff(ep.positions, axis=0), ep.actions, atol=0.05)
        # Every saved image is from a contact state where the protocol says so, and the
        # simulator's ground truth agrees with the protocol's contact flag.
        force = ep.optional["force"]
        assert ep.contact[0], "the first image is taken after pressing into contact"
        assert np.array_equal(ep.contact, force >= cfg.contact_force_n)
        truth_contact = ~np.isnan(ep.optional["truth_centroid"][:, 0])
        assert np.all(truth_contact[ep.contact])
        assert np.all(np.diff(ep.timestamps) > 0)


def test_stick_episodes_lift_off_and_press_again(tmp_path):
    # The paper's random moves on three axes leave the stick and come back; a lift reads no force.
    collect("sim:stick", tmp_path, CollectConfig(episodes=6, seed=0))
    report = contact_report(tmp_path)
    assert report.episodes == 6 and report.lost_and_regained >= 3, report
    assert 0.2 < report.frames_in_contact < 0.9, report
    for ep in arrays_of(tmp_path).values():
        assert np.all(ep["force"][~ep["contact"]] < 0.05)


def test_leaves_and_returns_reads_the_contact_flags():
    assert leaves_and_returns(np.array([1, 1, 1], bool)) == (False, False)
    assert leaves_and_returns(np.array([1, 0, 0], bool)) == (True, False)
    assert leaves_and_returns(np.array([0, 1, 0, 1], bool)) == (True, True)
    assert leaves_and_returns(np.array([0, 0], bool)) == (False, False)


def test_a_dataset_from_before_lift_off_is_not_resumed_with_the_new_window(tmp_path):
    collect("sim:ball", tmp_path, CollectConfig(episodes=1, seed=0))
    meta = json.loads((tmp_path / "meta.json").read_text())
    del meta["z_window_mm"]  # as the depth band's datasets were written
    (tmp_path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="collected before lift-off"):
        collect("sim:ball", tmp_path, CollectConfig(episodes=2, seed=0), resume=True)


def test_same_seed_same_dataset_whatever_the_workers(tmp_path):
    collect("sim:ball", tmp_path / "one", CollectConfig(episodes=4, seed=7))
    collect("sim:ball", tmp_path / "two", CollectConfig(episodes=4, seed=7), workers=2)
    collect("sim:ball", tmp_path / "other", CollectConfig(episodes=4, seed=8))
    assert_same_datasets(arrays_of(tmp_path / "one"), arrays_of(tmp_path / "two"))
    with pytest.raises(AssertionError):
        assert_same_datasets(arrays_of(tmp_path / "one"), arrays_of(tmp_path / "other"))


def test_existing_dataset_needs_resume_with_the_same_settings(tmp_path):
    collect("sim:ball", tmp_path, CollectConfig(episodes=1, seed=0))
    with pytest.raises(ConfigError, match="--resume"):
        collect("sim:ball", tmp_path, CollectConfig(episodes=2, seed=0))
    with pytest.raises(ConfigError, match="seed"):
        collect("sim:ball", tmp_path, CollectConfig(episodes=2, seed=1), resume=True)
    collect("sim:ball", tmp_path, CollectConfig(episodes=2, seed=0), resume=True)
    assert episode_indices(tmp_path) == [0, 1]


def test_cancel_stops_cleanly_and_keeps_what_was_written(tmp_path):
    cancel = threading.Event()
    seen = []

    def progress(p):
        seen.append(p.done)
        if p.done >= 2:
            cancel.set()

    final = collect("sim:ball", tmp_path, CollectConfig(episodes=50, seed=0), progress=progress, cancel=cancel)
    assert 2 <= final.done < 50
    assert EpisodeStore(tmp_path).meta.episodes == len(episode_indices(tmp_path)) == final.done


@pytest.mark.parametrize("workers", [1, 2])
def test_kill_9_mid_run_leaves_a_dataset_that_loads_and_resumes(tmp_path, workers):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "tactile_studio.cli", "collect", "--rig", "sim:ball", "--episodes", "400",
           "--out", str(out), "--seed", "5", "--workers", str(workers)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while len(episode_indices(out)) < 4 and time.time() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # Orphaned workers notice the parent is gone and stop; wait until no file has appeared for 1 s.
    written, still_since = episode_indices(out), time.time()
    while time.time() - still_since < 1.0 and time.time() < deadline + 30:
        time.sleep(0.1)
        if episode_indices(out) != written:
            written, still_since = episode_indices(out), time.time()
    assert len(written) >= 4
    for i in written:  # every complete file loads
        read_episode(out / "episodes" / f"ep_{i:06d}.npz")
    n = max(written) + 2
    done = subprocess.run([*cmd[:7], str(n), *cmd[8:], "--resume"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert episode_indices(out) == list(range(n))
    assert not list((out / "episodes").glob(".*.tmp"))
    collect("sim:ball", tmp_path / "clean", CollectConfig(episodes=n, seed=5))
    assert_same_datasets(arrays_of(out), arrays_of(tmp_path / "clean"))


def _damage_images(path):
    """Flip one byte in the middle of the compressed images: the zip still opens."""
    import zipfile

    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("images.npy")
    name_len = int.from_bytes(raw[info.header_offset + 26:info.header_offset + 28], "little")
    extra_len = int.from_bytes(raw[info.header_offset + 28:info.header_offset + 30], "little")
    raw[info.header_offset + 30 + name_len + extra_len + info.compress_size // 2] ^= 0xFF
    path.write_bytes(bytes(raw))


def test_resume_recollects_corrupt_episodes_and_keeps_the_manifest(tmp_path):
    import json

    out = tmp_path / "d"
    collect("sim:ball", out, CollectConfig(episodes=4, seed=2))
    meta = json.loads((out / "meta.json").read_text())
    meta["extra"] = {"operator": "kim", "gel": "batch 7"}
    meta["calibration"] = {"gain": 2.5}  # a key of some newer version
    (out / "meta.json").write_text(json.dumps(meta))
    truncated = out / "episodes" / "ep_000001.npz"
    truncated.write_bytes(truncated.read_bytes()[:5000])
    with np.load(out / "episodes" / "ep_000002.npz") as data:
        arrays = dict(data)
    arrays["actions"][4] = np.nan
    np.savez_compressed(out / "episodes" / "ep_000002.npz", **arrays)
    _damage_images(out / "episodes" / "ep_000003.npz")

    seen = []
    final = collect("sim:ball", out, CollectConfig(episodes=5, seed=2), resume=True, progress=seen.append)
    assert final.done == 5 and final.written_now == 3  # ep 1 and 2 again, ep 4 new
    assert len(final.replaced) == 2 and seen[0].replaced == final.replaced
    assert "ep_000001.npz: unreadable or truncated" in final.replaced[0]
    assert "ep_000002.npz: actions[4] is" in final.replaced[1] and "corrupt/ep_000002.npz" in final.replaced[1]
    assert sorted(p.name for p in (out / "corrupt").iterdir()) == ["ep_000001.npz", "ep_000002.npz"]
    kept = json.loads((out / "meta.json").read_text())
    assert kept["extra"] == meta["extra"] and kept["calibration"] == meta["calibration"] and kept["episodes"] == 5
    # The quick check does not decompress images; --verify does, and repairs the last one.
    with pytest.raises(RecordingError, match="ep_000003.npz"):
        read_episode(out / "episodes" / "ep_000003.npz")
    final = collect("sim:ball", out, CollectConfig(episodes=5, seed=2), resume=True, verify=True)
    assert final.written_now == 1 and "ep_000003.npz" in final.replaced[0]
    # Now every file is valid and the dataset is the one a clean run makes.
    collect("sim:ball", tmp_path / "clean", CollectConfig(episodes=5, seed=2))
    assert_same_datasets(arrays_of(out), arrays_of(tmp_path / "clean"))
    assert json.loads((out / "meta.json").read_text())["extra"] == meta["extra"]


def test_resume_refuses_when_no_file_fits_the_manifest(tmp_path):
    import json

    out = tmp_path / "d"
    collect("sim:ball", out, CollectConfig(episodes=2, seed=0))
    meta = json.loads((out / "meta.json").read_text())
    meta["num_actions"] = 16
    (out / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match="none of its 2 episode files fits its meta.json .*15 actions, the "
                                             "manifest says 16.*nothing was moved"):
        collect("sim:ball", out, CollectConfig(episodes=3, num_actions=16, seed=0), resume=True)
    assert episode_indices(out) == [0, 1] and not (out / "corrupt").exists()


def test_the_collect_command_takes_verify_only_with_resume(tmp_path, capsys):
    from tactile_studio.cli import main

    assert main(["collect", "--episodes", "1", "--out", str(tmp_path / "d"), "--verify"]) == 2
    assert "--verify checks an existing dataset: use it with --resume" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_collect_settings_that_no_manifest_may_hold_are_refused():
    with pytest.raises(ConfigError, match="num_actions must be an integer from 1 to 10000, got 1000000000"):
        CollectConfig(num_actions=10**9)
    with pytest.raises(ConfigError, match="action_xy_mm must be at most 1000 mm"):
        CollectConfig(action_xy_mm=3e38)
