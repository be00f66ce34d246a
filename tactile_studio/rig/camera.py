"""CameraSensor: a GelSight / DIGIT / GelSight Mini style webcam sensor, read through OpenCV.

A grabber thread keeps only the newest frame (so a slow consumer never sees a stale
one); :meth:`CameraSensor.read` waits for a frame grabbed after the call began. Frames are
warped (optional four corners), cropped by a border fraction, and turned from OpenCV's
BGR to RGB here; BGR never leaves this module.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from tactile_studio.errors import ConfigError, DeviceNotConnectedError, DeviceTimeoutError
from tactile_studio.rig.base import MODEL_SIZE
from tactile_studio.rig.images import to_model_image

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CameraConfig:
    """Which camera, at what size, and how to cut the gel out of its frame."""

    device: int | str = 0  # index (0), device path (/dev/video2), video file, or stream URL
    width: int | None = None  # requested capture size (px); the camera may pick the nearest it has
    height: int | None = None
    fps: float | None = None  # requested rate; for video files, the playback rate (default: the file's)
    crop_fraction: float = 0.0  # border cut from each side, as a fraction of width and height
    warp_corners: tuple[tuple[float, float], ...] | None = None  # gel corners (x, y) px: TL, TR, BR, BL
    warp_size: tuple[int, int] | None = None  # (H, W) after the warp; default: the corners' extent
    background_frames: int = 10  # median of this many no-contact frames
    read_timeout_s: float = 1.0  # a read waits at most this for a fresh frame
    open_timeout_s: float = 5.0  # the first frame after opening
    loop: bool = True  # video files only: start again at the end (False: the end is a disconnect)

    def __post_init__(self) -> None:
        if isinstance(self.device, bool) or not isinstance(self.device, (int, str)) or self.device == "":
            raise ConfigError(f"CameraConfig.device must be an index, a path or a URL, got {self.device!r}")
        if isinstance(self.device, str) and self.device.strip().isdigit():
            object.__setattr__(self, "device", int(self.device))
        if isinstance(self.device, int) and self.device < 0:  # OpenCV can crash on a negative index
            raise ConfigError(f"CameraConfig.device = {self.device} is not a camera: an index is 0 or more "
                              "(0 is the first camera), or give a device path, a video file or a URL")
        for name in ("width", "height"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value <= 0):
                raise ConfigError(f"CameraConfig.{name} must be a positive integer (px) or None, got {value!r}")
        for name in ("fps", "read_timeout_s", "open_timeout_s"):
            value = getattr(self, name)
            if value is None and name == "fps":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0 < value < math.inf):
                raise ConfigError(f"CameraConfig.{name} must be a positive number, got {value!r}")
        if not (isinstance(self.crop_fraction, (int, float)) and 0.0 <= self.crop_fraction < 0.5):
            raise ConfigError(f"CameraConfig.crop_fraction must be in [0, 0.5), got {self.crop_fraction!r}")
        if isinstance(self.background_frames, bool) or not isinstance(self.background_frames, int) or (
            self.background_frames < 1
        ):
            raise ConfigError(f"CameraConfig.background_frames must be an integer >= 1, got {self.background_frames!r}")
        if self.warp_corners is not None:
            try:
                corners = np.asarray(self.warp_corners, dtype=float)
            except (TypeError, ValueError):
                corners = np.zeros(0)
            if corners.shape != (4, 2) or not np.all(np.isfinite(corners)):
                raise ConfigError(
                    f"CameraConfig.warp_corners must be four (x, y) pixel points TL, TR, BR, BL, got {self.warp_corners!r}"
                )
            object.__setattr__(self, "warp_corners", tuple(tuple(float(v) for v in c) for c in corners))
        if self.warp_size is not None:
            ok = len(self.warp_size) == 2 and all(isinstance(v, int) and v > 0 for v in self.warp_size)
            if not ok:
                raise ConfigError(f"CameraConfig.warp_size must be (H, W) positive integers, got {self.warp_size!r}")
            if self.warp_corners is None:
                raise ConfigError("CameraConfig.warp_size needs warp_corners")

    @property
    def is_file(self) -> bool:
        """A video file (played at its frame rate, looped), rather than a live camera."""
        return isinstance(self.device, str) and "://" not in self.device and not self.device.startswith("/dev/")


def _warp_matrix(corners, size):
    import cv2  # OpenCV loads with the first camera, not with the config (`stage status`)

    src = np.asarray(corners, dtype=np.float32)
    if size is None:
        w = max(np.linalg.norm(src[1] - src[0]), np.linalg.norm(src[2] - src[3]))
        h = max(np.linalg.norm(src[3] - src[0]), np.linalg.norm(src[2] - src[1]))
        size = (max(1, round(h)), max(1, round(w)))
    h, w = size
    dst = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float32)
    return cv2.getPerspectiveTransform(src, dst), (h, w)


class CameraSensor:
    """A camera looking at a gel, implementing :class:`tactile_studio.rig.base.TactileSensor`.

    Args:
        config: device, size, crop and warp.

    Raises:
        DeviceNotConnectedError: the device does not open or gives no first frame.
    """

    def __init__(self, config: CameraConfig):
        self.config = config
        self._cv = threading.Condition()
        self._raw: np.ndarray | None = None  # newest BGR frame, as captured
        self._raw_time = 0.0
        self._error: str | None = None
        self._closing = False
        self._background: np.ndarray | None = None
        self._cap = self._open()
        self._thread = threading.Thread(target=self._grab_loop, name=f"camera {config.device}", daemon=True)
        self._thread.start()
        try:
            self._wait_frame(time.monotonic() - 1e9, config.open_timeout_s, "first frame")
        except BaseException:
            self.close()
            raise
        first = self._raw
        self._warp = None
        if config.warp_corners is not None:
            self._warp = _warp_matrix(config.warp_corners, config.warp_size)
        self._native = self._process(first).shape[:2]
        log.info("camera %s open: captured %s, native %s", config.device, first.shape[:2], self._native)

    def _open(self):
        import cv2  # OpenCV loads with the first camera, not with the config (`stage status`)

        cfg = self.config
        if cfg.is_file and not os.path.isfile(cfg.device):
            raise DeviceNotConnectedError(f"camera video file {cfg.device!r} does not exist")
        cap = cv2.VideoCapture(cfg.device)
        if not cap.isOpened():
            cap.release()
            hint = " (list cameras with `v4l2-ctl --list-devices` or `ls /dev/video*`)" if not cfg.is_file else ""
            raise DeviceNotConnectedError(f"camera {cfg.device!r} did not open{hint}")
        if not cfg.is_file:
            if cfg.width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
            if cfg.height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
            if cfg.fps:
                cap.set(cv2.CAP_PROP_FPS, cfg.fps)
        return cap

    def _grab_loop(self) -> None:
        import cv2  # OpenCV loads with the first camera, not with the config (`stage status`)

        cfg = self.config
        period = 0.0
        if cfg.is_file:
            fps = cfg.fps or self._cap.get(cv2.CAP_PROP_FPS) or 30.0
            period = 1.0 / fps
        failures_since = None
        next_time = time.monotonic()
        while not self._closing:
            ok, frame = self._cap.read()
            now = time.monotonic()
            if ok and frame is not None and frame.ndim == 3:
                failures_since = None
                with self._cv:
                    self._raw, self._raw_time = frame, now
                    self._cv.notify_all()
                if period:
                    next_time = max(next_time + period, now - period)
                    time.sleep(max(0.0, next_time - time.monotonic()))
                continue
            if cfg.is_file and cfg.loop and self._raw is not None:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                continue
            failures_since = failures_since or now
            if cfg.is_file or now - failures_since > cfg.read_timeout_s:
                with self._cv:
                    what = "video file ended" if cfg.is_file else "camera stopped delivering frames (unplugged?)"
                    self._error = f"camera {cfg.device!r}: {what}"
                    self._cv.notify_all()
                log.error("%s", self._error)
                return
            time.sleep(0.005)

    def _wait_frame(self, after: float, timeout_s: float, what: str) -> np.ndarray:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                if self._raw is not None and self._raw_time > after:
                    return self._raw
                if self._error:
                    raise DeviceNotConnectedError(self._error)
                if self._closing:
                    raise DeviceNotConnectedError(f"camera {self.config.device!r} is closed")
                left = deadline - time.monotonic()
                if left <= 0:
                    if what == "first frame":
                        raise DeviceNotConnectedError(f"camera {self.config.device!r} opened but gave no frame")
                    raise DeviceTimeoutError(f"camera {self.config.device!r}: no {what} within {timeout_s:g} s")
                self._cv.wait(min(left, 0.05))

    def _process(self, bgr: np.ndarray) -> np.ndarray:
        """Captured BGR frame -> warped, cropped RGB ``uint8 (H, W, 3)``."""
        import cv2  # OpenCV loads with the first camera, not with the config (`stage status`)

        img = bgr
        if self._warp is not None:
            matrix, (h, w) = self._warp
            img = cv2.warpPerspective(img, matrix, (w, h), flags=cv2.INTER_LINEAR)
        f = self.config.crop_fraction
        if f > 0:
            h, w = img.shape[:2]
            dy, dx = int(round(h * f)), int(round(w * f))
            img = img[dy : h - dy, dx : w - dx]
        return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))

    # ----------------------------------------------------------------- TactileSensor protocol
    @property
    def native_size(self) -> tuple[int, int]:
        return tuple(self._native)

    def read(self) -> np.ndarray:
        """A frame grabbed after this call began: RGB ``uint8 (H, W, 3)`` at the native size."""
        raw = self._wait_frame(time.monotonic(), self.config.read_timeout_s, "fresh frame")
        return self._process(raw)

    def model_image(self) -> np.ndarray:
        """:meth:`read` area-downsampled to the model's ``uint8 (48, 64, 3)``."""
        return to_model_image(self.read(), MODEL_SIZE)

    def capture_background(self, n_frames: int | None = None) -> np.ndarray:
        """Median of ``n_frames`` fresh frames; call it with nothing touching the gel."""
        n = n_frames or self.config.background_frames
        frames = np.stack([self.read() for _ in range(n)])  # (N, H, W, 3)
        self._background = np.median(frames, axis=0).astype(np.uint8)
        return self._background.copy()

    def background(self) -> np.ndarray:
        """The no-contact frame (captured on first use; refresh with :meth:`capture_background`)."""
        if self._background is None:
            self.capture_background()
        return self._background.copy()

    def close(self) -> None:
        """Stop the grabber and release the device. Safe to call twice."""
        self._closing = True
        thread = getattr(self, "_thread", None)
        if thread is not None and thread.is_alive():
            thread.join(timeout=2.0)
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __enter__(self) -> CameraSensor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"CameraSensor({self.config.device!r}, native_size={getattr(self, '_native', None)})"
