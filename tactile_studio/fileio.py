"""Crash-safe file writing, shared by recordings, checkpoints, goals and runs, and the defensive
reading of the small JSON files they carry (a leaf module)."""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from tactile_studio.errors import ConfigError, RecordingError

MAX_JSON_BYTES = 4 * 1024 * 1024  # manifests, sidecars and reports are a few kB; a huge one is not ours


def fsync_dir(path: Path) -> None:
    """Make a rename in ``path`` durable (best effort where directories cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, write) -> None:
    """Write a file via ``write(fileobj)`` to a temporary name, fsync, then rename over ``path``.

    A crash or ``kill -9`` at any moment leaves either the old file or the new one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fchmod(f.fileno(), 0o644)  # mkstemp makes 0600; recordings are ordinary files
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(path.parent)


def check_directory_path(path: Path, *, option: str, what: str) -> None:
    """Refuse an output directory ``path`` that is, or lies under, a regular file.

    Args:
        option: the option that named it (``--out``), for the message.
        what: what the directory is for, e.g. "a dataset directory (it is created if missing)".
    """
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                raise ConfigError(f"{option} {path}: {p} is a file, not a directory; give {what}")
            return


@dataclass(frozen=True)
class Skipped:
    """A file that was refused while listing a folder (a goal's sidecar, a run's manifest), and why."""

    path: Path
    reason: str

    def describe(self, root: Path | None = None) -> str:
        """``runs/x/run.json: holds a list, expected a JSON object`` (the path relative to ``root``)."""
        shown = self.path
        if root is not None:
            try:
                shown = self.path.relative_to(root)
            except ValueError:
                pass
        return f"{shown.as_posix()}: {self.reason}"


def json_kind(value) -> str:
    """What a JSON value is, in words, for messages: ``a list``, ``null``..."""
    return {list: "a list", str: "a string", int: "a number", float: "a number", bool: "true/false",
            type(None): "null"}.get(type(value), type(value).__name__)


def read_json_object(path: Path) -> dict:
    """A JSON file that must hold an object; RecordingError (without the path) says what is wrong."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_JSON_BYTES:
            raise RecordingError(f"{path.stat().st_size / 2**20:.0f} MB, too large for a manifest")
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RecordingError("missing") from None
    except UnicodeDecodeError:
        raise RecordingError("not UTF-8 text") from None
    except OSError as exc:
        raise RecordingError(f"cannot be read ({exc.strerror or exc})") from None
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise RecordingError(f"not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise RecordingError(f"holds {json_kind(data)}, expected a JSON object")
    return data
