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
import math
import zipfile
import zlib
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


# Sanity bounds of a manifest: far beyond any real dataset, small enough that nothing
# derived from them (windows per episode, arrays per episode) can exhaust memory.
MAX_ACTIONS = 10_000  # actions per episode (the paper: 15-18)
MAX_IMAGE_SIDE = 8192  # px
MAX_ACTION_MM = 1000.0  # per-step displacement: no stage moves a metre in one step
MAX_POSITION_MM = 100_000.0
# what numpy raises on a truncated, corrupt or incomplete .npz
_UNREADABLE = (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError, zlib.error)
_META_KEYS = ("format_version", "rig", "task", "image_size", "native_size", "action_repeat", "action_bounds_mm",
              "num_actions", "seed", "episodes", "z_window_mm", "extra")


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
    # (floor, ceiling) of z around first contact, mm (``ZWindow``); None: collected before lift-off,
    # when a depth band below first contact kept every episode pressed
    z_window_mm: tuple[float, float] | None = None
    format_version: int = FORMAT_VERSION
    extra: dict = field(default_factory=dict)
    other_keys: dict = field(default_factory=dict)  # keys of a newer writer, kept when rewriting

    def to_json(self) -> dict:
        return {**self.other_keys,
                "format_version": self.format_version, "rig": self.rig, "task": self.task,
                "image_size": list(self.image_size),
                "native_size": None if self.native_size is None else list(self.native_size),
                "action_repeat": self.action_repeat, "action_bounds_mm": list(self.action_bounds_mm),
                "num_actions": self.num_actions, "seed": self.seed, "episodes": self.episodes,
                **({} if self.z_window_mm is None else {"z_window_mm": list(self.z_window_mm)}), "extra": self.extra}

    @classmethod
    def from_json(cls, data: dict, source: Path) -> DatasetMeta:
        """Validate every field (type and range); RecordingError names ``source``, the key and what is right."""
        if not isinstance(data, dict):
            raise RecordingError(f"{source}: malformed manifest: expected a JSON object with the keys of DatasetMeta")
        missing = [k for k in ("format_version", "rig", "image_size", "action_repeat", "action_bounds_mm",
                               "num_actions", "seed") if k not in data]
        if missing:
            raise RecordingError(f"{source}: malformed manifest: missing {', '.join(missing)}")

        def bad(key: str, expected: str):
            raise RecordingError(f"{source}: {key} must be {expected}, got {data[key]!r}")

        def integer(key: str, lo: int, hi: int | None, what: str) -> int:
            v = data[key]
            if not _is_int(v) or v < lo or (hi is not None and v > hi):
                bad(key, f"an integer from {lo}" + (f" to {hi}" if hi is not None else "") + f" ({what})")
            return int(v)

        def size(key: str) -> tuple[int, int]:
            v = data[key]
            if not (isinstance(v, list) and len(v) == 2 and all(_is_int(x) and 1 <= x <= MAX_IMAGE_SIDE for x in v)):
                bad(key, f"[height, width] in pixels, each from 1 to {MAX_IMAGE_SIDE}")
            return int(v[0]), int(v[1])

        if not _is_int(data["format_version"]):
            bad("format_version", f"the integer {FORMAT_VERSION}")
        if data["format_version"] != FORMAT_VERSION:
            raise RecordingError(f"{source}: format version {data['format_version']}, "
                                 f"this tool reads version {FORMAT_VERSION}")
        if not isinstance(data["rig"], str) or not data["rig"]:
            bad("rig", "the rig spec it was recorded on (a non-empty string, e.g. 'sim:ball')")
        if data.get("task") is not None and not isinstance(data["task"], str):
            bad("task", "a task name (ball, stick, die) or null")
        bounds = data["action_bounds_mm"]
        if not (isinstance(bounds, list) and len(bounds) == 3
                and all(_is_number(v) and 0 <= v <= MAX_ACTION_MM for v in bounds)):
            bad("action_bounds_mm", f"3 numbers from 0 to {MAX_ACTION_MM:g} (+- mm per step in x, y, z)")
        if data.get("native_size") is not None:
            native = size("native_size")
        else:
            native = None
        if not isinstance(data.get("extra", {}), dict):
            bad("extra", "a JSON object")
        window = data.get("z_window_mm")
        if window is not None and not (isinstance(window, list) and len(window) == 2
                                       and all(_is_number(v) and abs(v) <= MAX_ACTION_MM for v in window)
                                       and window[0] <= 0 <= window[1]):
            bad("z_window_mm", "[floor, ceiling] in mm around first contact, floor <= 0 <= ceiling")
        return cls(rig=data["rig"], task=data.get("task"), image_size=size("image_size"), native_size=native,
                   action_repeat=integer("action_repeat", 1, MAX_ACTIONS, "steps each random action is held"),
                   action_bounds_mm=tuple(float(v) for v in bounds),
                   num_actions=integer("num_actions", 1, MAX_ACTIONS, "actions per episode"),
                   seed=integer("seed", 0, None, "the collection seed"),
                   episodes=integer("episodes", 0, None, "episodes written") if "episodes" in data else 0,
                   z_window_mm=None if window is None else (float(window[0]), float(window[1])),
                   extra=dict(data.get("extra", {})),
                   other_keys={k: v for k, v in data.items() if k not in _META_KEYS})


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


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


def _check_layout(layout: dict[str, tuple[tuple, np.dtype]], meta: DatasetMeta | None, source: str) -> None:
    """Names, dtypes and shapes (``name -> (shape, dtype)``) against the schema and the manifest."""
    for name in REQUIRED:
        if name not in layout:
            raise RecordingError(f"{source}: array {name!r} is missing")
    unknown = set(layout) - set(_SCHEMA)
    if unknown:
        raise RecordingError(f"{source}: unknown arrays {sorted(unknown)}")
    shape_a = layout["actions"][0]
    t = shape_a[0] if len(shape_a) == 2 else -1
    for name, (shape, arr_dtype) in layout.items():
        dtype, trailing, lead = _SCHEMA[name]
        if arr_dtype != np.dtype(dtype):
            raise RecordingError(f"{source}: {name} has dtype {arr_dtype}, expected {dtype}")
        length = t if lead == "T" else t + 1
        if trailing is None:
            size = meta.image_size if (meta and name == "images") else (meta.native_size if meta else None)
            expected = (length, *size, 3) if size else None
            if len(shape) != 4 or shape[0] != length or shape[3] != 3 or (expected and shape != expected):
                raise RecordingError(f"{source}: {name} has shape {shape}, expected {expected or (length, 'H', 'W', 3)}")
        elif shape != (length, *trailing):
            raise RecordingError(f"{source}: {name} has shape {shape}, expected {(length, *trailing)}")
    if meta is not None and t != meta.num_actions:
        raise RecordingError(f"{source}: {t} actions, the manifest says {meta.num_actions}")


def _check_values(arrays: dict[str, np.ndarray], source: str) -> None:
    """Actions, positions and timestamps must be finite and physically possible (NaN would poison training)."""
    for name, limit, unit in (("actions", MAX_ACTION_MM, "mm per step"), ("positions", MAX_POSITION_MM, "mm"),
                              ("timestamps", None, "s")):
        arr = arrays.get(name)
        if arr is None:
            continue
        ok = np.isfinite(arr) if limit is None else (np.abs(arr) <= limit)  # NaN compares False
        if not ok.all():
            row = int(np.argwhere(~ok)[0][0])
            where = "finite" if limit is None else f"finite and within +-{limit:g} {unit}"
            raise RecordingError(f"{source}: {name}[{row}] is {arr[row].tolist()}; {name} must be {where}")


def validate_episode(arrays: dict[str, np.ndarray], meta: DatasetMeta | None, source: str) -> None:
    """Raise RecordingError naming ``source`` and the problem if ``arrays`` break the schema."""
    _check_layout({name: (arr.shape, arr.dtype) for name, arr in arrays.items()}, meta, source)
    _check_values(arrays, source)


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
    except _UNREADABLE as exc:
        raise RecordingError(f"{path}: unreadable or truncated episode file ({exc.__class__.__name__}: {exc})") from None
    validate_episode(arrays, meta, str(path))
    required = {name: arrays.pop(name) for name in REQUIRED}
    return Episode(**required, optional=arrays)


_HEADER_ONLY = ("images", "native")  # the big arrays: a quick check reads only their .npy headers


def check_episode_file(path: Path, meta: DatasetMeta | None = None, *, full: bool = False) -> None:
    """Raise RecordingError if episode file ``path`` is unreadable or breaks the schema.

    The quick check (default) opens the zip (a truncated file has no directory), reads the
    small arrays in full and only the headers (dtype, shape) of the images. ``full``
    decompresses everything and checks every CRC, which also finds damage inside the
    images; it takes about 3x as long (7400 episodes: 4.6 s vs 12.6 s, warm cache, no
    native frames; native frames make the full check some 25x slower again).
    """
    path = Path(path)
    if full:
        read_episode(path, meta)
        return
    try:
        with zipfile.ZipFile(path) as zf:
            layout, arrays = {}, {}
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    raise RecordingError(f"{path}: unexpected member {info.filename!r} (not an array)")
                name = info.filename[:-4]
                with zf.open(info) as f:
                    if name in _HEADER_ONLY:
                        version = np.lib.format.read_magic(f)
                        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                       else np.lib.format.read_array_header_2_0)
                        shape, _, dtype = read_header(f)
                        layout[name] = (tuple(shape), dtype)
                    else:
                        arr = np.lib.format.read_array(f, allow_pickle=False)
                        arrays[name] = arr
                        layout[name] = (arr.shape, arr.dtype)
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such episode file") from None
    except _UNREADABLE as exc:
        raise RecordingError(f"{path}: unreadable or truncated episode file ({exc.__class__.__name__}: {exc})") from None
    _check_layout(layout, meta, str(path))
    _check_values(arrays, str(path))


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


def leaves_and_returns(contact: np.ndarray) -> tuple[bool, bool]:
    """(lost, regained) of one episode's contact flags, (T+1,) bool: it lost contact after having
    it, and it touched again after losing it (a lift and a press elsewhere, in the paper's data)."""
    flags = np.asarray(contact, dtype=bool)
    touched = np.flatnonzero(flags)
    if touched.size == 0:
        return False, False
    lost = np.flatnonzero(~flags[touched[0]:])
    if lost.size == 0:
        return False, False
    return True, bool(flags[touched[0] + lost[0]:].any())


@dataclass(frozen=True)
class ContactReport:
    """How a dataset's episodes keep, lose and regain contact."""

    episodes: int
    lost: int  # lost contact at least once after the first touch
    lost_and_regained: int  # ...and touched again later
    frames_in_contact: float  # fraction of all frames

    def describe(self) -> str:
        n = max(self.episodes, 1)
        return (f"{self.lost_and_regained} of {self.episodes} episodes lift off and press again "
                f"({100 * self.lost_and_regained / n:.0f} %); {self.lost - self.lost_and_regained} lose contact "
                f"for good; {100 * self.frames_in_contact:.0f} % of the frames are in contact")


def contact_report(root: Path) -> ContactReport:
    """:class:`ContactReport` of the dataset at ``root`` (reads only each file's contact flags)."""
    lost = regained = total = touching = 0
    indices = episode_indices(Path(root))
    for index in indices:
        path = episode_path(Path(root), index)
        try:
            with np.load(path, allow_pickle=False) as data:
                contact = np.asarray(data["contact"], dtype=bool)
        except _UNREADABLE as exc:
            raise RecordingError(f"{path}: unreadable contact flags ({exc.__class__.__name__}: {exc})") from None
        was_lost, again = leaves_and_returns(contact)
        lost += was_lost
        regained += was_lost and again
        total += contact.size
        touching += int(contact.sum())
    return ContactReport(episodes=len(indices), lost=lost, lost_and_regained=regained,
                         frames_in_contact=touching / total if total else 0.0)
