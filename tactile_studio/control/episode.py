"""Run any controller on any rig for N steps, and record the run as a directory.

A run (the authors: 20 steps) starts as data collection does: reset (simulator), go to
the start pose with a small random offset, press until contact, press a random depth
further. Each step the controller sees the frame and the action really executed; its
answer is clipped to the data's action bounds, to the travel box, and to a depth band
below first contact that follows the object (too much force: up; contact lost: down),
and sent through the contact guard. These are the same rules as
:mod:`tactile_studio.data.collect`; they are restated in :class:`RunConfig` because
``control`` may not import ``data`` (docs/architecture.md). Files go through the leaf
:mod:`tactile_studio.fileio`.

A run directory, written whole or not at all (a temporary sibling directory, every file
fsync'ed, then renamed)::

    run.json        controller, rig, goal truth, final metrics, timings, per-step scalars
    goal.png        the goal image as given (native size)
    goal_model.png  the goal at the model size, 48x64
    arrays.npz      frames (N+1, 48, 64, 3) uint8, actions_mm (N, 3) executed,
                    commanded_mm (N, 3), positions_mm (N+1, 3), costs (N,) NaN = none,
                    replan_s (N,), planned (N,) bool (the step ran the planner),
                    truth_centroid_mm (N+1, 2) NaN = none, force_n (N+1,) NaN = unknown,
                    MPC only: plans_mm (N, H, 3) NaN = no plan, predictions (N, H, h, w, 3) uint8
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import tempfile
import threading
import time
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from tactile_studio.control import Controller, ControlStep, Observation
from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.fileio import fsync_dir
from tactile_studio.rig.base import MODEL_SIZE, GroundTruth, Rig, lift
from tactile_studio.rig.contact import DepthBand, guarded_stage, in_contact, press_to_contact
from tactile_studio.rig.images import to_model_image

RUN_FORMAT_VERSION = 1


@dataclass(frozen=True)
class RunConfig:
    """How a run starts and which limits every action obeys (the collection protocol's values)."""

    steps: int = 20  # control steps per run (the authors: 20)
    action_xy_mm: float = 6.0  # +- per step, the data's bound
    action_z_mm: float = 0.5
    press_depth_mm: tuple[float, float] = (0.3, 1.0)  # drawn per run, past first contact
    depth_band_mm: tuple[float, float] = (0.15, 1.4)  # z stays this far below first contact
    start_jitter_mm: float = 2.0
    contact_step_mm: float = 0.2
    contact_force_n: float = 0.05  # contact where a load cell reads above this...
    contact_deviation: float = 6.0  # ...else where the image deviates this much (levels)
    max_force_n: float = 6.0  # the guard refuses downward moves above this
    relief_mm: float = 0.4  # the band's shift when the force is too high or contact is lost
    max_deviation: float = 120.0  # image-based guard limit for rigs without a load cell
    save_native: bool = False  # also keep the native frames (25x the disk)

    def __post_init__(self) -> None:
        if not isinstance(self.steps, int) or self.steps < 1:
            raise ConfigError(f"RunConfig.steps must be a positive integer, got {self.steps!r}")
        for name in ("action_xy_mm", "action_z_mm", "start_jitter_mm", "contact_step_mm", "relief_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"RunConfig.{name} must be a finite number >= 0, got {v!r}")

    @property
    def bounds_mm(self) -> np.ndarray:
        return np.array([self.action_xy_mm, self.action_xy_mm, self.action_z_mm])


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


class RigSession:
    """A rig with its guard and contact test, for one run or one goal capture."""

    def __init__(self, rig: Rig, cfg: RunConfig):
        self.rig, self.cfg = rig, cfg
        self.stage = guarded_stage(rig, cfg)
        self.background = rig.sensor.background()
        self.commanded = np.asarray(self.stage.position_mm, dtype=float)
        self.band: DepthBand | None = None

    def in_contact(self, frame: np.ndarray | None = None) -> bool:
        return in_contact(self.rig, self.background, self.cfg, frame)

    def start(self, rng: np.random.Generator) -> None:
        """Reset (simulator), go to the start pose plus jitter, press until contact and deeper."""
        cfg, rig, limits = self.cfg, self.rig, self.stage.limits
        if rig.is_simulated:
            rig.reset(rng)
        self.background = rig.sensor.background()
        start = rig.start_mm if rig.start_mm is not None else np.asarray(self.stage.position_mm, dtype=float)
        jitter = rng.uniform(-cfg.start_jitter_mm, cfg.start_jitter_mm, size=2)
        self.stage.move_to(*limits.clip(start + np.array([*jitter, 0.0])))
        self._press(rng)

    def reposition(self, offset_xy_mm, rng: np.random.Generator) -> None:
        """Lift off, move by ``offset_xy_mm`` above the object, press until contact and deeper
        (how a stick is deflected another way: the paper's Fig. 3)."""
        self.lift()
        here = np.asarray(self.stage.position_mm, dtype=float)
        self.stage.move_to(*self.stage.limits.clip(here + np.array([*offset_xy_mm, 0.0])))
        self._press(rng)

    def _press(self, rng: np.random.Generator) -> None:
        cfg, limits = self.cfg, self.stage.limits
        z_contact = press_to_contact(self.stage, self.in_contact, cfg)
        self.band = DepthBand(z_contact, cfg, limits.z_mm, guard=self.stage)
        target = np.asarray(self.stage.position_mm, dtype=float).copy()
        target[2] = np.clip(z_contact - rng.uniform(*cfg.press_depth_mm), self.band.lo, self.band.hi)
        self.commanded = np.asarray(self.stage.position_mm, dtype=float)
        self.move(target - self.commanded)

    def move(self, action_mm) -> np.ndarray:
        """Clip ``action_mm`` to the bounds, the box and the depth band, move; returns the executed action."""
        if self.band is None:
            raise ConfigError("start() the session before moving it")
        action = np.clip(np.asarray(action_mm, dtype=float).reshape(3), -self.cfg.bounds_mm, self.cfg.bounds_mm)
        target = self.stage.limits.clip(self.commanded + action)
        target[2] = np.clip(target[2], self.band.lo, self.band.hi)
        target = self.stage.move_to_holding_depth(*target)  # the guard may refuse the downward part
        executed = target - self.commanded
        self.commanded = target
        return executed

    def lift(self) -> None:
        self.commanded = lift(self.stage, None if self.rig.start_mm is None else self.rig.start_mm[2])


Progress = Callable[[int, ControlStep, np.ndarray], None]  # (step, answer, frame before it)


def run_episode(rig: Rig, controller: Controller, goal: np.ndarray, *, config: RunConfig | None = None,
                rng: np.random.Generator, goal_truth: dict | None = None, progress: Progress | None = None,
                cancel: threading.Event | None = None, lift: bool = True) -> RunRecord:
    """Start the rig, then let ``controller`` act for ``config.steps`` steps toward ``goal``.

    Args:
        rig: any rig; a simulated one is reset from ``rng`` and scored with its ground truth.
        controller: a :class:`~tactile_studio.control.Controller`.
        goal: RGB uint8 (H, W, 3) goal image (native or model size).
        config: the run protocol.
        rng: seeds the reset, the start jitter and the press depth (not the controller).
        goal_truth: :func:`truth_dict` of the goal, where known (the benchmark's goals).
        progress: called after each step with the step index, the answer and the frame.
        cancel: set it to stop after the current step; the record says ``cancelled``.
        lift: lift the sensor off after the final frame.
    """
    cfg = config or RunConfig()
    session = RigSession(rig, cfg)
    session.start(rng)
    controller.reset(goal, session.background)
    frames, natives, positions, truths, forces = [], [], [], [], []
    executed_all, commanded_all, answers = [], [], []

    def observe() -> np.ndarray:
        frame = rig.sensor.read()
        frames.append(to_model_image(frame, MODEL_SIZE))
        if cfg.save_native:
            natives.append(frame)
        positions.append(np.asarray(session.stage.position_mm, dtype=np.float32))
        truths.append(truth_dict(rig.ground_truth()))
        force = rig.force_n()
        forces.append(np.nan if force is None else force)
        return frame

    t_start = time.perf_counter()
    frame, executed, cancelled = observe(), None, False
    for step in range(cfg.steps):
        if cancel is not None and cancel.is_set():
            cancelled = True
            break
        answer = controller.act(Observation(frame=frame, executed_mm=executed, position_mm=positions[-1], step=step))
        session.band.update(rig.force_n(), session.in_contact(frame))
        executed = session.move(answer.action_mm)
        commanded_all.append(np.asarray(answer.action_mm, dtype=np.float32).reshape(3))
        executed_all.append(executed.astype(np.float32))
        answers.append(answer)
        if progress is not None:
            progress(step, answer, frame)
        frame = observe()
    final_truth = truths[-1]
    if lift:
        session.lift()
    arrays = _arrays(frames, natives, positions, truths, forces, executed_all, commanded_all, answers)
    goal_model = to_model_image(np.asarray(goal), MODEL_SIZE)
    metrics = final_metrics(goal, frames[-1], goal_truth, final_truth)
    replan = arrays["replan_s"][arrays["planned"]] if arrays["planned"].any() else arrays["replan_s"]
    info = {"run_s": time.perf_counter() - t_start, "cancelled": cancelled, "config": asdict(cfg),
            "replan_s_median": float(np.median(replan)) if replan.size else None}
    return RunRecord(controller=controller.name, rig=rig.spec, task=rig.task, goal=np.asarray(goal),
                     goal_model=goal_model, arrays=arrays, goal_truth=goal_truth, metrics=metrics, info=info)


def _arrays(frames, natives, positions, truths, forces, executed, commanded, answers) -> dict[str, np.ndarray]:
    n = len(answers)
    out = {
        "frames": np.stack(frames),
        "positions_mm": np.stack(positions).astype(np.float32),
        "actions_mm": np.asarray(executed, dtype=np.float32).reshape(n, 3),
        "commanded_mm": np.asarray(commanded, dtype=np.float32).reshape(n, 3),
        "costs": np.array([np.nan if a.cost is None else a.cost for a in answers], dtype=np.float64),
        "replan_s": np.array([a.replan_s for a in answers], dtype=np.float64),
        "planned": np.array([a.plan_mm is not None for a in answers], dtype=bool),
        "force_n": np.asarray(forces, dtype=np.float32),
        "truth_centroid_mm": np.array([[np.nan, np.nan] if t is None or t["centroid_mm"] is None else t["centroid_mm"]
                                       for t in truths], dtype=np.float32),
    }
    if natives:
        out["native"] = np.stack(natives)
    if truths and truths[0] is not None and truths[0]["die_top_face"] is not None:
        out["truth_die_face"] = np.array([t["die_top_face"] for t in truths], dtype=np.int16)
    shaped = [a for a in answers if a.plan_mm is not None and a.predicted is not None]
    if shaped:
        plan_shape, pred_shape = shaped[0].plan_mm.shape, shaped[0].predicted.shape
        plans = np.full((n, *plan_shape), np.nan, dtype=np.float32)
        preds = np.zeros((n, *pred_shape), dtype=np.uint8)
        for i, a in enumerate(answers):
            if a.plan_mm is not None and a.predicted is not None:
                plans[i], preds[i] = a.plan_mm, a.predicted
        out["plans_mm"], out["predictions"] = plans, preds
    return out


# ---------------------------------------------------------------------- files
def _write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RecordingError("could not encode a PNG")
    return buf.tobytes()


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
        _write(tmp / "goal.png", _png(record.goal))
        _write(tmp / "goal_model.png", _png(record.goal_model))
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
    from tactile_studio import imageio  # a leaf module; imported here to keep this file's header as it is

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
