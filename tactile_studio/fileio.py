"""Crash-safe file writing, shared by recordings, checkpoints, goals and runs (a leaf module)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from tactile_studio.errors import ConfigError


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
