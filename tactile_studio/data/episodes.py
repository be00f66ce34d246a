"""The recordings format: one ``.npz`` file per episode plus a ``meta.json`` manifest.

A dataset directory::

    meta.json                 manifest (format version, rig, task, sizes, action bounds, count)
    episodes/ep_000000.npz    one file per episode, written atomically

Every file is written to a temporary name in the same directory, flushed, fsync'ed and
renamed over its final name, so a crash or ``kill -9`` leaves either the old file or the
new one, never half a file; at most the episode in flight is lost. Episode files are
named by index, so several worker processes can write into one dataset without locks.

Arrays of an episode with ``T`` actions (``T + 1`` observations):

==================  =======  ====================  ====  ===============================
array               dtype    shape                 unit  meaning
==================  =======  ====================  ====  ===============================
images              uint8    (T+1, 48, 64, 3)      -     model-size RGB frame after each step
native              uint8    (T+1, H, W, 3)        -     native RGB frames (optional)
actions             float32  (T, 3)                mm    displacement applied at step t
positions           float32  (T+1, 3)              mm    stage position at each frame
timestamps          float64  (T+1,)                s     time of each frame since episode start
force               float32  (T+1,)                N     normal force (optional: sim / load cell)
contact             bool     (T+1,)                -     the protocol's contact test passed
truth_object_pos    float32  (T+1, 3)              mm    sim ground truth (optional)
truth_centroid      float32  (T+1, 2)              mm    pressure centroid on the gel, NaN = none
truth_die_face      int16    (T+1,)                -     die top face (die only)
truth_stick_deg     float32  (T+1, 2)              deg   stick deflection (stick only)
==================  =======  ====================  ====  ===============================
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tactile_studio.errors import RecordingError
from tactile_studio.fileio import atomic_write_bytes

FORMAT_VERSION = 1
META_NAME = "meta.json"
EPISODE_DIR = "episodes"

# name -> (dtype, trailing shape or None for "image-like, checked against the manifest",
#          leading length: "T" actions or "T+1" observations)
_SCHEMA: dict[str, tuple[str, tuple | None, str]] = {
    "images": ("uint8", None, "T+1"),
    "native": ("uint8", None, "T+1"),
    "actions": ("float32", (3,), "T"),
    "positions": ("float32", (3,), "T+1"),
    "timestamps": ("float64", (), "T+1"),
    "force": ("float32", (), "T+1"),
    "contact": ("bool", (), "T+1"),
    "truth_object_pos": ("float32", (3,), "T+1"),
    "truth_centroid": ("float32", (2,), "T+1"),
    "truth_die_face": ("int16", (), "T+1"),
    "truth_stick_deg": ("float32", (2,), "T+1"),
}
REQUIRED = ("images", "actions", "positions", "timestamps", "contact")


@dataclass
class Episode:
    """One trajectory. See the module docstring for every array's dtype, shape and unit."""

    images: np.ndarray
    actions: np.ndarray
    positions: np.ndarray
    timestamps: np.ndarray
    contact: np.ndarray
    optional: dict[str, np.ndarray] = field(default_factory=dict)  # native, force, truth_*

    @property
    def num_actions(self) -> int:
        return int(self.actions.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        return {"images": self.images, "actions": self.actions, "positions": self.positions,
                "timestamps": self.timestamps, "contact": self.contact, **self.optional}


@dataclass(frozen=True)
class DatasetMeta:
    """The manifest of a dataset directory."""

    rig: str
    task: str | None
    image_size: tuple[int, int]  # (H, W) of ``images``
    native_size: tuple[int, int] | None  # (H, W) of ``native`` where saved
    action_repeat: int
    action_bounds_mm: tuple[float, float, float]  # +- per axis
    num_actions: int  # T per episode
    seed: int
    episodes: int = 0
    format_version: int = FORMAT_VERSION
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"format_version": self.format_version, "rig": self.rig, "task": self.task,
                "image_size": list(self.image_size),
                "native_size": None if self.native_size is None else list(self.native_size),
                "action_repeat": self.action_repeat, "action_bounds_mm": list(self.action_bounds_mm),
                "num_actions": self.num_actions, "seed": self.seed, "episodes": self.episodes, "extra": self.extra}

    @classmethod
    def from_json(cls, data: dict, source: Path) -> DatasetMeta:
        try:
            version = int(data["format_version"])
            if version != FORMAT_VERSION:
                raise RecordingError(f"{source}: format version {version}, this tool reads version {FORMAT_VERSION}")
            native = data.get("native_size")
            return cls(rig=str(data["rig"]), task=data.get("task"), image_size=tuple(data["image_size"]),
                       native_size=None if native is None else tuple(native),
                       action_repeat=int(data["action_repeat"]),
                       action_bounds_mm=tuple(float(v) for v in data["action_bounds_mm"]),
                       num_actions=int(data["num_actions"]), seed=int(data["seed"]),
                       episodes=int(data.get("episodes", 0)), extra=dict(data.get("extra", {})))
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{source}: malformed manifest ({exc!r}); expected the keys of DatasetMeta") from None


def write_meta(root: Path, meta: DatasetMeta) -> None:
    atomic_write_bytes(Path(root) / META_NAME, lambda f: f.write(json.dumps(meta.to_json(), indent=2).encode()))


def read_meta(root: Path) -> DatasetMeta:
    path = Path(root) / META_NAME
    if not path.is_file():
        raise RecordingError(f"{root} is not a dataset: {META_NAME} is missing (make one with `tactile-studio collect`)")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{path}: not valid JSON ({exc})") from None
    return DatasetMeta.from_json(data, path)


def episode_path(root: Path, index: int) -> Path:
    return Path(root) / EPISODE_DIR / f"ep_{index:06d}.npz"


def episode_indices(root: Path) -> list[int]:
    """Indices of the complete episode files (temporary files of a killed writer are ignored)."""
    folder = Path(root) / EPISODE_DIR
    if not folder.is_dir():
        return []
    out = []
    for p in folder.glob("ep_*.npz"):
        try:
            out.append(int(p.stem[3:]))
        except ValueError:
            continue
    return sorted(out)


def remove_stale_temporaries(root: Path) -> int:
    """Delete temporary files a killed writer left behind; returns how many."""
    n = 0
    for p in (Path(root) / EPISODE_DIR).glob(".ep_*.tmp"):
        p.unlink(missing_ok=True)
        n += 1
    return n


def validate_episode(arrays: dict[str, np.ndarray], meta: DatasetMeta | None, source: str) -> None:
    """Raise RecordingError naming ``source`` and the problem if ``arrays`` break the schema."""
    for name in REQUIRED:
        if name not in arrays:
            raise RecordingError(f"{source}: array {name!r} is missing")
    unknown = set(arrays) - set(_SCHEMA)
    if unknown:
        raise RecordingError(f"{source}: unknown arrays {sorted(unknown)}")
    t = arrays["actions"].shape[0] if arrays["actions"].ndim == 2 else -1
    for name, arr in arrays.items():
        dtype, trailing, lead = _SCHEMA[name]
        if arr.dtype != np.dtype(dtype):
            raise RecordingError(f"{source}: {name} has dtype {arr.dtype}, expected {dtype}")
        length = t if lead == "T" else t + 1
        if trailing is None:
            size = meta.image_size if (meta and name == "images") else (meta.native_size if meta else None)
            expected = (length, *size, 3) if size else None
            if arr.ndim != 4 or arr.shape[0] != length or arr.shape[3] != 3 or (expected and arr.shape != expected):
                raise RecordingError(f"{source}: {name} has shape {arr.shape}, expected {expected or (length, 'H', 'W', 3)}")
        elif arr.shape != (length, *trailing):
            raise RecordingError(f"{source}: {name} has shape {arr.shape}, expected {(length, *trailing)}")
    if meta is not None and t != meta.num_actions:
        raise RecordingError(f"{source}: {t} actions, the manifest says {meta.num_actions}")


def write_episode(root: Path, index: int, episode: Episode, meta: DatasetMeta | None = None) -> Path:
    """Validate and atomically write episode ``index``; returns its path."""
    arrays = episode.arrays()
    path = episode_path(root, index)
    validate_episode(arrays, meta, str(path))
    atomic_write_bytes(path, lambda f: np.savez_compressed(f, **arrays))
    return path


def read_episode(path: Path, meta: DatasetMeta | None = None) -> Episode:
    """Load and validate one episode file; a truncated or malformed file is a RecordingError."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such episode file") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise RecordingError(f"{path}: unreadable or truncated episode file ({exc.__class__.__name__}: {exc})") from None
    validate_episode(arrays, meta, str(path))
    required = {name: arrays.pop(name) for name in REQUIRED}
    return Episode(**required, optional=arrays)


class EpisodeStore:
    """A dataset directory: its manifest and its episode files."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.meta = read_meta(self.root)

    def indices(self) -> list[int]:
        return episode_indices(self.root)

    def __len__(self) -> int:
        return len(self.indices())

    def read(self, index: int) -> Episode:
        return read_episode(episode_path(self.root, index), self.meta)
