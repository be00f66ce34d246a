"""CameraSensor through OpenCV, reading a video file generated with cv2.VideoWriter."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tactile_studio.errors import ConfigError, DeviceNotConnectedError
from tactile_studio.rig import TactileSensor
from tactile_studio.rig.camera import CameraConfig, CameraSensor
from tests.fakes import make_video

H, W = 120, 160  # the size make_video writes


@pytest.fixture
def video(tmp_path):
    return make_video(tmp_path / "gel.avi")


def test_reads_rgb_frames_at_native_size(video):
    with CameraSensor(CameraConfig(device=video)) as cam:
        assert isinstance(cam, TactileSensor)
        assert cam.native_size == (H, W)
        frame = cam.read()
        assert frame.dtype == np.uint8 and frame.shape == (H, W, 3)
        r, g, b = frame[H // 4 + 8, W // 8 + 8].astype(int)
        assert r > 200 and g < 60 and b < 60  # OpenCV's BGR red came out as RGB red
        assert cam.model_image().shape == (48, 64, 3)


def test_reads_are_fresh_frames(video):
    with CameraSensor(CameraConfig(device=video, fps=50.0)) as cam:
        frames = [cam.read() for _ in range(4)]
    assert any(not np.array_equal(a, b) for a, b in zip(frames, frames[1:], strict=False))


def test_crop_and_warp(video):
    with CameraSensor(CameraConfig(device=video, crop_fraction=0.1)) as cam:
        assert cam.native_size == (H - 2 * 12, W - 2 * 16)
    corners = ((W // 8, H // 4), (W // 4 - 1, H // 4), (W // 4 - 1, H // 2 - 1), (W // 8, H // 2 - 1))
    with CameraSensor(CameraConfig(device=video, warp_corners=corners, warp_size=(30, 40))) as cam:
        frame = cam.read()
        assert frame.shape == (30, 40, 3)
        inner = frame[3:-3, 3:-3].reshape(-1, 3).mean(axis=0)
        assert inner[0] > 200 and inner[1] < 60  # the warp picked out the red square


def test_background_is_the_median_of_frames(video):
    with CameraSensor(CameraConfig(device=video, background_frames=5)) as cam:
        bg = cam.background()
        assert bg.shape == (H, W, 3) and bg.dtype == np.uint8
        # the moving dot is in few frames, so the median is mostly the grey gel there
        assert abs(int(bg[H // 2, W // 2 + 20].mean()) - 128) < 30
        assert cam.background() is not bg  # a copy, cached


def test_end_of_video_without_loop_is_a_disconnect(tmp_path):
    short = make_video(tmp_path / "short.avi", n_frames=3, fps=100.0)
    with CameraSensor(CameraConfig(device=short, loop=False, read_timeout_s=0.5)) as cam:
        time.sleep(0.2)
        with pytest.raises(DeviceNotConnectedError, match="ended"):
            for _ in range(10):
                cam.read()


def test_looping_video_keeps_going(tmp_path):
    short = make_video(tmp_path / "short.avi", n_frames=3, fps=100.0)
    with CameraSensor(CameraConfig(device=short, read_timeout_s=0.5)) as cam:
        for _ in range(8):
            cam.read()


def test_camera_index_that_does_not_open():
    with pytest.raises(DeviceNotConnectedError, match="did not open"):
        CameraSensor(CameraConfig(device=97))


def test_missing_video_file(tmp_path):
    with pytest.raises(DeviceNotConnectedError, match="does not exist"):
        CameraSensor(CameraConfig(device=str(tmp_path / "nope.avi")))


@pytest.mark.parametrize("bad", [dict(device=True), dict(width=0), dict(fps=-1.0), dict(crop_fraction=0.5),
                                 dict(warp_corners=((0, 0), (1, 0), (1, 1))), dict(background_frames=0),
                                 dict(warp_size=(10, 10))])
def test_config_validation_names_the_field(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        CameraConfig(**bad)


def test_digit_strings_are_indices():
    assert CameraConfig(device="2").device == 2 and not CameraConfig(device="/dev/video2").is_file
