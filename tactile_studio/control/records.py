"""Recorded runs: the run directory, its metrics, and goal images from files.

What :func:`~tactile_studio.control.episode.run_episode` returns (:class:`RunRecord`), how
it is scored against the goal (:func:`final_metrics`, from the simulator's truth where
known), and how it is written and read back. A run directory, written whole or not at all
(a temporary sibling directory, every file fsync'ed, then renamed)::

    run.json        controller, rig, goal truth, final metrics, timings, per-step scalars
    goal.png        the goal image as given (native size)
    goal_model.png  the goal at the model size, 48x64
    arrays.npz      frames (N+1, 48, 64, 3) uint8, actions_mm (N, 3) executed,
                    commanded_mm (N, 3), positions_mm (N+1, 3), costs (N,) NaN = none,
                    replan_s (N,), planned (N,) bool (the step ran the planner),
                    truth_centroid_mm (N+1, 2) NaN = none, force_n (N+1,) NaN = unknown,
                    edge_clip_mm (N, 3) what the travel box cut off each action's target
                    (runs before issue 25 lack it), move_s (N,) the seconds each move and
                    the frame after it took, step_s (N,) each whole step's (runs before issue
                    26 lack both),
                    MPC only: plans_mm (N, H, 3) NaN = no plan, predictions (N, H, h, w, 3) uint8

Files go through the leaves :mod:`tactile_studio.fileio` and :mod:`tactile_studio.imageio`.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.fileio import fsync_dir
from tactile_studio.imageio import encode_png
from tactile_studio.rig.base import MODEL_SIZE, GroundTruth
from tactile_studio.rig.images import to_model_image

RUN_FORMAT_VERSION = 1


@dataclass
class RunRecord:
    """One recorded run; arrays as in the module docstring."""

    controller: str
    rig: str
    task: str | None
    goal: np.ndarray  # RGB uint8 (H, W, 3), as given
    goal_model: np.ndarray  # (48, 64, 3)
    arrays: dict[str, np.ndarray]
    goal_truth: dict | None = None  # centroid_mm, die_top_face, stick_deflection_deg
    metrics: dict = field(default_factory=dict)  # l2_mm, mse, success, final truth
    info: dict = field(default_factory=dict)  # timings, config, cancelled, seed...

    @property
    def steps(self) -> int:
        return int(self.arrays["actions_mm"].shape[0])


def truth_dict(truth: GroundTruth | None) -> dict | None:
    """The parts of a simulator ground truth that score a run, JSON-ready."""
    if truth is None:
        return None
    c = truth.contact_centroid_mm
    return {"centroid_mm": None if c is None else [float(v) for v in c],
            "die_top_face": truth.die_top_face,
            "stick_deflection_deg": None if truth.stick_deflection_deg is None
            else [float(v) for v in truth.stick_deflection_deg],
            "force_n": float(truth.force_n)}


def image_mse(a: np.ndarray, b: np.ndarray) -> float:
    """Pixel MSE of two RGB uint8 images at the model size, in [0, 1] units."""
    x = to_model_image(a, MODEL_SIZE).astype(np.float64) / 255.0
    y = to_model_image(b, MODEL_SIZE).astype(np.float64) / 255.0
    return float(np.mean((x - y) ** 2))


def centroid_l2_mm(goal_truth: dict | None, truth: dict | None) -> float | None:
    """The distance (mm) between two true pressure centroids (:func:`truth_dict` entries);
    None when either is unknown or shows no contact. The one formula behind every ``l2_mm``."""
    g = None if not goal_truth else goal_truth.get("centroid_mm")
    f = None if not truth else truth.get("centroid_mm")
    if g is None or f is None:
        return None
    return float(np.linalg.norm(np.subtract(g, f)))


def why_no_l2(goal_truth: dict | None, final_truth: dict | None) -> str | None:
    """Why a run has no ``l2_mm`` (None when it has one): said in the run's metrics."""
    if not goal_truth:
        return "the goal has no ground truth (an uploaded image, or captured on hardware): compare the image MSE"
    if not final_truth:
        return "the rig has no ground truth (not a simulator): compare the image MSE"
    if goal_truth.get("centroid_mm") is None:
        return "the goal shows no contact"
    if final_truth.get("centroid_mm") is None:
        return "the final frame shows no contact"
    return None


def final_metrics(goal: np.ndarray, final: np.ndarray, goal_truth: dict | None, final_truth: dict | None) -> dict:
    """l2_mm between the true pressure centroids (None when either shows no contact, and then
    ``l2_missing`` says why), the final-image MSE, success (die: the goal face on top; None
    for other tasks) and, for the stick, deflection_err_deg (the L2 between the goal's and
    the final stick deflections)."""
    out: dict = {"mse": image_mse(goal, final), "l2_mm": centroid_l2_mm(goal_truth, final_truth), "success": None}
    if out["l2_mm"] is None:
        out["l2_missing"] = why_no_l2(goal_truth, final_truth)
    if goal_truth and final_truth:
        gd, fd = goal_truth.get("stick_deflection_deg"), final_truth.get("stick_deflection_deg")
        if gd is not None and fd is not None:  # what the stick task really asks for; images see it only partly
            out["deflection_err_deg"] = float(np.linalg.norm(np.subtract(gd, fd)))
        if goal_truth.get("die_top_face") is not None:
            out["success"] = bool(final_truth.get("die_top_face") == goal_truth["die_top_face"])
        out["final_truth"] = final_truth
    return out


def start_metrics(goal: np.ndarray, first: np.ndarray, goal_truth: dict | None, start_truth: dict | None,
                  position_mm) -> dict:
    """Where a run started, scored as its end is (:func:`final_metrics`' formulas on the first observation).

    ``l2_mm``: the true centroids' distance at the start (None without the simulator's truth, or
    without contact: then compare ``mse``, the start image's MSE to the goal, as the final MSE is
    compared); ``truth``: the start's :func:`truth_dict`; ``position_mm``: the stage there; for
    the die, ``goal_on_start_face``: the goal's face was already on top when the run began (its
    success then says nothing of the controller).
    """
    out: dict = {"l2_mm": centroid_l2_mm(goal_truth, start_truth), "mse": image_mse(goal, first),
                 "truth": start_truth, "position_mm": [float(v) for v in np.asarray(position_mm).reshape(-1)]}
    goal_face = (goal_truth or {}).get("die_top_face")
    start_face = (start_truth or {}).get("die_top_face")
    if goal_face is not None and start_face is not None:
        out["goal_on_start_face"] = bool(goal_face == start_face)
    return out


EDGE_HELD_MM = 0.05  # an action is held at the travel edge when the box cuts more than this off its target


def edge_held(edge_clip_mm: np.ndarray) -> dict:
    """How many of a run's actions the travel box held back: ``steps`` (any axis cut by more than
    :data:`EDGE_HELD_MM`), per axis ``x``/``y``/``z``, and ``of`` (the actions).

    Args:
        edge_clip_mm: (N, 3) the target the action asked for minus the target inside the box, mm.
    """
    clip = np.abs(np.asarray(edge_clip_mm, dtype=float).reshape(-1, 3)) > EDGE_HELD_MM  # (N, 3)
    return {"steps": int(clip.any(axis=1).sum()), "of": int(clip.shape[0]),
            **{axis: int(n) for axis, n in zip("xyz", clip.sum(axis=0), strict=True)}, "threshold_mm": EDGE_HELD_MM}


def edge_note(held: dict | None) -> str | None:
    """``13 of 20 actions held at the travel edge (y 13)``, or None when none was (or not recorded)."""
    if not isinstance(held, dict) or not isinstance(held.get("steps"), int) or held["steps"] <= 0:
        return None
    axes = ", ".join(f"{a} {held[a]}" for a in "xyz" if isinstance(held.get(a), int) and held[a] > 0)
    return f"{held['steps']} of {held.get('of', '?')} actions held at the travel edge" + (f" ({axes})" if axes else "")


def _write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def run_ending(info: dict) -> str | None:
    """How a run ended early, from its ``info``: ``failed`` (the runner caught an error), ``stopped``
    (a STOP or an alarm), ``cancelled``; None for a run that did all its steps."""
    for word in ("failed", "stopped", "cancelled"):
        if info.get(word):
            return word
    return None


def write_run(run_dir: Path, record: RunRecord) -> Path:
    """Write ``record`` to ``run_dir`` atomically (RecordingError if it exists already)."""
    run_dir = Path(run_dir)
    if run_dir.exists():
        raise RecordingError(f"{run_dir} already exists; runs are never overwritten, choose a new --out")
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{run_dir.name}.", suffix=".tmp", dir=run_dir.parent))
    try:
        meta = {"format_version": RUN_FORMAT_VERSION, "controller": record.controller, "rig": record.rig,
                "task": record.task, "steps": record.steps, "goal_truth": record.goal_truth,
                "metrics": record.metrics, "info": record.info,
                "costs": [None if not math.isfinite(c) else c for c in record.arrays["costs"].tolist()],
                "replan_s": record.arrays["replan_s"].tolist(),
                "actions_mm": record.arrays["actions_mm"].tolist()}
        _write(tmp / "run.json", json.dumps(meta, indent=2).encode())
        _write(tmp / "goal.png", encode_png(record.goal, "goal"))
        _write(tmp / "goal_model.png", encode_png(record.goal_model, "goal_model"))
        buf = io.BytesIO()
        np.savez_compressed(buf, **record.arrays)
        _write(tmp / "arrays.npz", buf.getvalue())
        os.rename(tmp, run_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(run_dir.parent)
    return run_dir


def read_image(path: Path) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3), read through :func:`tactile_studio.imageio.read_image`.

    Raises:
        RecordingError: the file is missing, not an image, over the size caps (checked before
            decoding), grayscale, or has transparent pixels.
    """
    from tactile_studio import imageio

    return imageio.read_image(Path(path))


def goal_from_file(path: Path, native_size: tuple[int, int]) -> tuple[np.ndarray, str | None]:
    """Load a goal image for a sensor of ``native_size`` (H, W).

    The model size (48x64) and the native size are taken as they are; another size with the
    same aspect ratio (within 2 %) is resized to the native size, with a warning returned;
    any other shape is refused.

    Returns:
        (RGB uint8 image, warning or None).

    Raises:
        RecordingError: the file is missing or not an image, too large, grayscale or transparent
            (:func:`read_image`).
        ConfigError: the image cannot be a frame of this sensor.
    """
    image = read_image(path)
    h, w = image.shape[:2]
    if (h, w) in (tuple(MODEL_SIZE), tuple(native_size)):
        return image, None
    nh, nw = native_size
    if abs((w / h) / (nw / nh) - 1.0) > 0.02:
        raise ConfigError(f"{path}: a {w}x{h} goal image cannot be a frame of this sensor ({nw}x{nh}, or the "
                          f"model's {MODEL_SIZE[1]}x{MODEL_SIZE[0]}); capture the goal with the same sensor")
    resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA if w > nw else cv2.INTER_LINEAR)
    return resized, f"{path}: goal image is {w}x{h}, resized to the sensor's {nw}x{nh}"


def read_run(run_dir: Path) -> RunRecord:
    """Load a run directory (for the studio's review panel); RecordingError if it is incomplete."""
    run_dir = Path(run_dir)
    try:
        meta = json.loads((run_dir / "run.json").read_text())
        with np.load(run_dir / "arrays.npz", allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError as exc:
        raise RecordingError(f"{run_dir} is not a complete run directory ({exc.filename} is missing)") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise RecordingError(f"{run_dir}: unreadable run ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{run_dir}/run.json holds a JSON {type(meta).__name__}, expected an object")
    for key, kind in (("controller", str), ("rig", str), ("metrics", dict), ("info", dict)):
        if key in meta and not isinstance(meta[key], kind):
            raise RecordingError(f"{run_dir}/run.json: {key!r} is {meta[key]!r}, expected a {kind.__name__}")
    if "controller" not in meta or "rig" not in meta:
        raise RecordingError(f"{run_dir}/run.json names no controller or rig: not a run written by this tool")
    return RunRecord(controller=meta["controller"], rig=meta["rig"], task=meta.get("task"),
                     goal=read_image(run_dir / "goal.png"), goal_model=read_image(run_dir / "goal_model.png"),
                     arrays=arrays, goal_truth=meta.get("goal_truth"), metrics=meta.get("metrics", {}),
                     info=meta.get("info", {}))


def list_runs(root: Path) -> list[Path]:
    """Complete run directories under ``root`` (temporary ones of an interrupted writer are skipped)."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(p.parent for p in root.rglob("run.json") if not p.parent.name.startswith("."))
