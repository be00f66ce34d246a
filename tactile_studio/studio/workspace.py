"""Reading the workspace defensively: one bad file is skipped with a notice, never a traceback.

The workspace (``recordings/``) holds what earlier sessions, other tools and people left
there: a ``run.json`` that is ``[]``, a truncated ``arrays.npz``, an ``eval.json`` that is a
list. Listing it must never stop the studio. Each ``scan_*`` function here returns what is
usable and a :class:`Skipped` for every file it refused, naming the file and the reason; the
panels show those in a visible line (and the log gets a warning).

The checks are cheap (small JSON files, a zip's central directory, file existence): a
scan never decodes frames. What only shows up when an item is opened (a corrupt member
inside a readable zip) is caught where it is opened, and reported the same way.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterable
from pathlib import Path

from tactile_studio.errors import RecordingError
from tactile_studio.fileio import Skipped, json_kind, read_json_object  # one of each for the package; re-exported


def check_npz(path: Path, required: Iterable[str] = ()) -> None:
    """An ``.npz`` whose zip directory is readable and holds ``required`` arrays (nothing is decompressed)."""
    try:
        with zipfile.ZipFile(path) as zf:
            names = {n.removesuffix(".npy") for n in zf.namelist()}
    except FileNotFoundError:
        raise RecordingError("missing") from None
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise RecordingError(f"truncated or not an .npz file ({exc})") from None
    missing = [n for n in required if n not in names]
    if missing:
        raise RecordingError(f"has no {', '.join(missing)} array")


def mtime(path: Path) -> float:
    """Modification time for sorting; 0 for a file that vanished meanwhile."""
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0


def newest_first(paths: Iterable[Path]) -> list[Path]:
    return sorted(paths, key=mtime, reverse=True)


def _subdirs(folder: Path) -> list[Path]:
    try:
        return [p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")]
    except OSError:
        return []


def scan_datasets(datasets_dir: Path) -> tuple[list[Path], list[Skipped]]:
    """Dataset folders (with a ``meta.json`` that validates), newest first, and the refused manifests."""
    from tactile_studio.data.episodes import read_meta

    good, skipped = [], []
    for folder in _subdirs(Path(datasets_dir)):
        meta = folder / "meta.json"
        if not meta.is_file():
            continue  # not a dataset (yet): a collection writes meta.json first
        try:
            read_meta(folder)
        except Exception as exc:  # RecordingError, or whatever a stranger's file provokes
            skipped.append(Skipped(meta, reason_for(exc, meta)))
            continue
        good.append(folder)
    return newest_first(good), skipped


class _FileError(RecordingError):
    """A RecordingError that knows which file it is about."""

    def __init__(self, path: Path, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = path, reason


def check_run(run_dir: Path) -> None:
    """RecordingError naming the first bad file of a run directory (``Skipped``-ready)."""
    run_dir = Path(run_dir)
    try:
        meta = read_json_object(run_dir / "run.json")
        for key in ("controller", "rig"):
            if not isinstance(meta.get(key), str):
                raise RecordingError(f"{key} must be a string, got {json_kind(meta.get(key))}")
        for key in ("metrics", "info"):
            if meta.get(key) is not None and not isinstance(meta[key], dict):
                raise RecordingError(f"{key} must be an object, got {json_kind(meta[key])}")
    except RecordingError as exc:
        raise _FileError(run_dir / "run.json", str(exc)) from None
    try:
        check_npz(run_dir / "arrays.npz", required=("frames",))
    except RecordingError as exc:
        raise _FileError(run_dir / "arrays.npz", str(exc)) from None
    for name in ("goal.png", "goal_model.png"):
        if not (run_dir / name).is_file():
            raise _FileError(run_dir / name, "missing")


def scan_runs(runs_dir: Path) -> tuple[list[Path], list[Skipped]]:
    """Complete run directories (any depth, hidden ones skipped) that pass :func:`check_run`, newest first."""
    from tactile_studio.control.records import list_runs

    runs_dir = Path(runs_dir)
    try:
        found = list_runs(runs_dir)
    except OSError as exc:
        return [], [Skipped(runs_dir, f"cannot be listed ({exc.strerror or exc})")]
    good, skipped = [], []
    for run in found:
        if any(part.startswith(".") for part in run.relative_to(runs_dir).parts):
            continue  # a writer's temporary folder
        try:
            check_run(run)
        except _FileError as exc:
            skipped.append(Skipped(exc.path, exc.reason))
            continue
        good.append(run)
    return newest_first(good), skipped


def scan_models(models_dir: Path) -> tuple[list[Path], list[Skipped]]:
    """Model folders (with a ``model.pt``), newest first; a bad ``eval.json`` is refused, the model kept.

    ``model.pt`` itself is checked when a job loads it (loading a checkpoint is not cheap).
    """
    good, skipped = [], []
    for folder in _subdirs(Path(models_dir)):
        if not (folder / "model.pt").is_file():
            continue
        good.append(folder)
        report = folder / "eval.json"
        if report.exists():
            try:
                read_json_object(report)
            except RecordingError as exc:
                skipped.append(Skipped(report, str(exc)))
    return newest_first(good), skipped


def goal_digest(goal_model) -> str:
    """A short fingerprint of a run's goal (its 48x64 image, RGB uint8): runs toward the same
    goal image share it, whatever the goal is called now or whoever made the run."""
    import hashlib

    import numpy as np

    arr = np.ascontiguousarray(goal_model, dtype=np.uint8)
    return hashlib.sha1(arr.tobytes() + repr(arr.shape).encode()).hexdigest()[:12]


_MODEL_TASKS: dict[tuple[str, int, int], str | None] = {}  # (path, mtime_ns, size) -> task


def model_task(folder: Path) -> str | None:
    """The task a model folder's ``model.pt`` was trained on (None: not recorded, or unreadable).

    Read once per file version (the checkpoint is opened as data, ``weights_only``); a model
    whose checkpoint cannot be read shows up when a job loads it, with the reason.
    """
    path = Path(folder) / "model.pt"
    try:
        st = path.stat()
    except OSError:
        return None
    key = (str(path), st.st_mtime_ns, st.st_size)
    if key not in _MODEL_TASKS:
        try:
            from tactile_studio.model.checkpoint import read_checkpoint

            task = read_checkpoint(path).get("task")
        except Exception:  # RecordingError, or whatever a stranger's file provokes: the job will say
            task = None
        _MODEL_TASKS[key] = task if isinstance(task, str) else None
    return _MODEL_TASKS[key]


def reason_for(exc: Exception, path: Path) -> str:
    """Why ``path`` was refused, from the exception its reader raised (without repeating the path)."""
    text = str(exc)
    # read_meta's messages start with the file or folder they are about: do not say it twice
    for prefix in (f"{path}: ", f"{path.parent}: "):
        if text.startswith(prefix):
            text = text[len(prefix):]
    return text if isinstance(exc, RecordingError) else f"{exc.__class__.__name__}: {text}"


def notice(skipped: Iterable[Skipped], root: Path, *, what: str = "files") -> str:
    """The markdown line a panel shows for refused files ('' when there are none)."""
    items = list(skipped)
    if not items:
        return ""
    lines = [f"**Skipped {len(items)} unreadable {what}:**"]
    lines += [f"- `{s.describe(root)}`" for s in items]
    return "\n".join(lines)
