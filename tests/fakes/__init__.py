"""Test doubles: a fake GRBL board (grbl_device.py), small in-memory parts following base.py,
and a generated sensor video."""

from __future__ import annotations

import cv2
import numpy as np

from tactile_studio.errors import StageAlarmError
from tactile_studio.rig.base import GroundTruth, Limits, Rig


class FakeStage:
    """An instant, in-memory :class:`~tactile_studio.rig.base.Stage`; ``moves`` records every target."""

    def __init__(self, limits: Limits | None = None, start=(0.0, 0.0, 0.0)):
        self._limits = limits or Limits((-50.0, 50.0), (-50.0, 50.0), (-20.0, 10.0))
        self._pos = np.asarray(start, dtype=float)
        self._locked = False
        self.moves: list[np.ndarray] = []
        self.closed = False

    @property
    def position_mm(self) -> np.ndarray:
        return self._pos.copy()

    @property
    def limits(self) -> Limits:
        return self._limits

    @property
    def state(self) -> str:
        return "locked" if self._locked else "idle"

    def move_by(self, dx, dy, dz) -> None:
        self.move_to(*self._limits.target_for(self._pos, (dx, dy, dz)))

    def move_to(self, x, y, z) -> None:
        target = self._limits.check((x, y, z))
        if self._locked:
            raise StageAlarmError("locked")
        self.moves.append(target)
        self._pos = target

    def stop(self) -> None:
        self._locked = True

    def unlock(self) -> None:
        self._locked = False

    def home(self) -> None:
        self.move_to(0.0, 0.0, 0.0)

    def close(self) -> None:
        self.closed = True


class ContactSensor:
    """A gel under ``stage``: a bright dent grows by ``gain`` levels per mm below ``contact_z_mm``."""

    def __init__(self, stage, *, contact_z_mm=-2.0, gain=40.0, size=(60, 80)):
        self.stage, self.contact_z_mm, self.gain = stage, contact_z_mm, gain
        self._size = size
        self.reads = 0
        self.closed = False

    def depth_mm(self) -> float:
        return max(0.0, self.contact_z_mm - float(self.stage.position_mm[2]))

    @property
    def native_size(self) -> tuple[int, int]:
        return self._size

    def background(self) -> np.ndarray:
        return np.full((*self._size, 3), 100, np.uint8)

    def read(self) -> np.ndarray:
        self.reads += 1
        frame = self.background().astype(float)
        h, w = self._size
        frame[h // 3 : 2 * h // 3, w // 3 : 2 * w // 3] += self.gain * self.depth_mm()
        return np.clip(frame, 0, 255).astype(np.uint8)

    def close(self) -> None:
        self.closed = True


class FakeSimRig(Rig):
    """Stands in for ``open_rig("sim:<task>")``: a FakeStage, a ContactSensor and a force."""

    def __init__(self, task="ball"):
        stage = FakeStage(Limits((-10.0, 10.0), (-10.0, 10.0), (-5.0, 5.0)))
        super().__init__(stage, ContactSensor(stage, contact_z_mm=0.0), spec=f"sim:{task}", task=task)
        self.closed = False

    @property
    def is_simulated(self) -> bool:
        return True

    def ground_truth(self) -> GroundTruth:
        force = 2.0 * self.sensor.depth_mm()
        return GroundTruth(object_pos_mm=np.zeros(3), object_quat=np.array([1.0, 0, 0, 0]), force_n=force,
                           contact_area_mm2=0.0, contact_centroid_mm=None, max_indent_mm=self.sensor.depth_mm())

    def close(self) -> None:
        self.closed = True
        super().close()


def make_video(path, n_frames=12, fps=60.0, size=(120, 160)) -> str:
    """A sensor recording for CameraSensor: grey gel, a red (RGB) square left, a bright dot moving right."""
    h, w = size
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    for i in range(n_frames):
        bgr = np.full((h, w, 3), 128, np.uint8)
        bgr[h // 4 : h // 2, w // 8 : w // 4] = (0, 0, 255)  # BGR red
        cv2.circle(bgr, (w // 2 + 2 * i, h // 2), 6, (255, 255, 255), -1)
        writer.write(bgr)
    writer.release()
    return str(path)
