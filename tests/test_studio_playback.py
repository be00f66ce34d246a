"""Playing a recording back (issue 25, item 7): a step's frame, its numbers and the plots marked at it.

Synthetic episodes with known values, written as a collection writes them; a run recorded on
the simulator. Without a browser (``test_studio_browser_review.py`` drives the slider).
"""

from __future__ import annotations

import numpy as np
import pytest

from tactile_studio.data.episodes import DatasetMeta, Episode, write_episode, write_meta
from tactile_studio.studio.curves import MARKER, Series, plot_curves
from tactile_studio.studio.playback import episode_timeline, frame_at, native_note, plots_at, step_text

T = 5


def synthetic_dataset(root, *, native: bool, force: bool = True, episodes: int = 1):
    """A dataset of ``episodes`` episodes of T actions: frame k is grey level 40 k, x = k mm, force k/2 N."""
    write_meta(root, DatasetMeta(rig="sim:ball", task="ball", image_size=(48, 64),
                                 native_size=(96, 128) if native else None, action_repeat=1,
                                 action_bounds_mm=(1.0, 1.0, 0.5), num_actions=T, seed=0, episodes=episodes))
    for index in range(episodes):
        k = np.arange(T + 1)
        images = np.repeat(np.repeat(np.repeat((40 * k).astype(np.uint8)[:, None, None, None], 48, 1), 64, 2), 3, 3)
        optional = {}
        if native:
            optional["native"] = np.repeat(np.repeat(images, 2, axis=1), 2, axis=2)
        if force:
            optional["force"] = (k / 2).astype(np.float32)
        positions = np.stack([k, np.zeros(T + 1), -k / 10], axis=1).astype(np.float32)
        write_episode(root, index, Episode(images=images, actions=np.diff(positions, axis=0).astype(np.float32),
                                           positions=positions, timestamps=k * 0.1,
                                           contact=np.ones(T + 1, bool), optional=optional))
    return root


def test_a_step_shows_its_own_frame_and_numbers(tmp_path):
    timeline = episode_timeline(synthetic_dataset(tmp_path / "d", native=False), 0)
    assert timeline.last_step == T
    text = step_text(timeline, 3)
    assert "**step 3** of episode 0 (steps 0-5)" in text and "position (3.00, 0.00, -0.30) mm" in text
    assert "force 1.50 N" in text and "action (+1.00, +0.00, -0.10) mm" in text
    assert "no action (the last frame)" in step_text(timeline, T)
    # the 48x64 frame upscaled, its pixels those of step 3 (grey 120), not another step's
    image = frame_at(timeline, 3)
    assert image.shape[1] == 64 * 4 and image[-10, 10, 0] == 120
    assert frame_at(timeline, 1)[-10, 10, 0] == 40
    assert "48x64 frame upscaled" in native_note(timeline)


def test_full_size_is_the_native_frame_where_recorded(tmp_path):
    timeline = episode_timeline(synthetic_dataset(tmp_path / "d", native=True), 0)
    image = frame_at(timeline, 2)
    assert image.shape[1] == 128 and image.shape[0] > 96 and image[-5, 5, 0] == 80
    assert "native 128x96" in native_note(timeline)


def test_no_force_says_so(tmp_path):
    timeline = episode_timeline(synthetic_dataset(tmp_path / "d", native=False, force=False), 0)
    assert timeline.force is None and "force not recorded" in step_text(timeline, 1)
    assert plots_at(timeline, 1).dtype == np.uint8


def _marker_columns(image) -> np.ndarray:
    hit = np.all(image == np.array(MARKER, np.uint8), axis=2)
    return np.flatnonzero(hit.sum(axis=0) > 20)


def test_the_marker_moves_with_the_step():
    series = [Series("a", np.arange(11.0), np.arange(11.0))]
    left, _, right, _ = plot_curves(series, title="t", marker_x=0).frame_px
    at = {k: _marker_columns(plot_curves(series, title="t", marker_x=k).image) for k in (0, 5, 10)}
    assert abs(at[0].mean() - left) <= 2 and abs(at[10].mean() - right) <= 2
    assert abs(at[5].mean() - (left + right) / 2) <= 2
    assert _marker_columns(plot_curves(series, title="t").image).size == 0


def test_the_plots_are_marked_at_the_step(tmp_path):
    timeline = episode_timeline(synthetic_dataset(tmp_path / "d", native=False), 0)
    early, late = _marker_columns(plots_at(timeline, 1)), _marker_columns(plots_at(timeline, 4))
    assert early.size and late.size and late.mean() > early.mean() + 100


@pytest.mark.parametrize("step", [-3, 99])
def test_a_step_outside_the_recording_is_clipped(tmp_path, step):
    timeline = episode_timeline(synthetic_dataset(tmp_path / "d", native=False), 0)
    assert step_text(timeline, step).startswith(f"**step {0 if step < 0 else T}**")


def test_a_run_plays_back_with_its_native_frames_where_recorded():
    from types import SimpleNamespace

    from tactile_studio.studio.playback import run_timeline

    frames = np.zeros((3, 48, 64, 3), np.uint8)
    arrays = {"frames": frames, "positions_mm": np.zeros((3, 3)), "actions_mm": np.ones((2, 3)),
              "force_n": np.full(3, np.nan)}
    plain = run_timeline(SimpleNamespace(arrays=arrays), "mpc-1")
    assert plain.force is None and "force not recorded" in step_text(plain, 0)  # all NaN: no force sensor
    assert "48x64 frame upscaled" in native_note(plain) and "of run mpc-1 (steps 0-2)" in step_text(plain, 2)
    native = run_timeline(SimpleNamespace(arrays={**arrays, "native": np.zeros((3, 240, 320, 3), np.uint8)}), "m")
    assert frame_at(native, 1).shape[1] == 320 and "native 320x240 frames recorded with this run" in native_note(native)
