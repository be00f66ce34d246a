"""Goal images on disk: the one store the studio's Goals tab and ``tactile-studio goals`` share.

A goal named ``NAME`` is three files in ``recordings/goals/``::

    NAME.png          the native frame (RGB, e.g. 240x320)
    NAME_48x64.png    the model image (area-downsampled, what the predictor compares)
    NAME.json         {"name", "position_mm": [x, y, z] or null, "time": ISO 8601, "rig", "source",
                       "task": ball | stick | die | null, "truth": {...} or null}

``truth`` is what a simulated rig knew when the goal was captured
(:func:`tactile_studio.control.episode.truth_dict`: the true pressure centroid in mm, the
die's top face, the stick's deflection, the force, plus the object's pose); a run toward
the goal scores itself with it (``l2_mm``, die success). Uploaded goals and goals captured
on hardware have none, and their runs say so. ``task`` keeps goals apart by rig: a rig is
offered only the goals of its task (:func:`offered_goals`: a ball goal is never offered to
MPC on the stick); a sidecar without it (an older goal) takes the task of its ``sim:*`` rig,
else counts as unknown and stays offered.

A goal's identity is its file stem inside ``goals/``, validated like a typed name
(:meth:`GoalStore.check_name`); the ``name`` inside the sidecar is informational and never
used to build a path, so a sidecar saying ``"../victim"`` cannot make Delete or Rename touch
anything outside the folder. Sidecars that are not JSON objects, whose stem is not a valid
name, or whose image is missing are skipped and reported (:meth:`GoalStore.scan`). Images go
through :mod:`tactile_studio.imageio` (checked before decoding; PNGs written atomically).
:func:`capture_goal` captures from a rig (optionally moving or pressing first): the CLI's capture.
Delete moves a goal's files to ``goals/.trash/<stamp>-<name>/`` (renames, nothing copied or
lost); :meth:`GoalStore.restore` moves them back (the studio's Undo).
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from tactile_studio import imageio
from tactile_studio.control.episode import RunConfig
from tactile_studio.control.records import truth_dict
from tactile_studio.errors import ConfigError, RecordingError, RigSpecError
from tactile_studio.fileio import Skipped, atomic_write_bytes, read_json_object
from tactile_studio.rig import MODEL_SIZE, Rig, parse_sim_spec, to_model_image
from tactile_studio.rig.contact import contact_test, guarded_stage, lower_until_contact

log = logging.getLogger(__name__)

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
MODEL_SUFFIX = f"_{MODEL_SIZE[0]}x{MODEL_SIZE[1]}"
MAX_UPLOAD_BYTES = 32 * 1024 * 1024  # a goal is a 240x320 frame; a photo of one is a few MB
MAX_UPLOAD_PIXELS = 4096 * 4096  # checked from the header before decoding (imageio's cap)
TRASH_DIR = ".trash"  # inside goals/: hidden, so no listing sees it
TRASH_ID_RE = re.compile(r"^\d{8}T\d{12}Z-[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
# A goal image smaller than the model's own image (64x48) holds less than the predictor compares:
# it would be upscaled to the frame and carry no detail. The sensor's frames are 320x240.
MIN_GOAL_WIDTH, MIN_GOAL_HEIGHT = MODEL_SIZE[1], MODEL_SIZE[0]
PROBE_FEED_MM_MIN = 120.0  # pressing: the descent to first contact, as the studio's "Lower until contact" (2 mm/s)


@dataclass(frozen=True)
class Goal:
    """One goal as its sidecar describes it (the image is loaded on demand: :meth:`GoalStore.load`)."""

    name: str
    position_mm: tuple[float, float, float] | None
    time: str
    rig: str
    source: str = "capture"  # capture | upload
    task: str | None = None  # ball | stick | die; None: unknown
    truth: dict | None = None  # the simulator's truth at capture (see the module docstring)


def task_of_spec(spec: str) -> str | None:
    """The task a rig spec names (``sim:ball:bench`` -> ``ball``); None for a rig.toml, an empty
    or an unreadable spec (a goal file's ``rig`` is not trusted to be valid)."""
    try:
        parsed = parse_sim_spec(spec)
    except RigSpecError:
        return None
    return None if parsed is None else parsed[0]


def offered_goals(goals: list[Goal], task: str | None) -> tuple[list[Goal], list[Goal]]:
    """(the goals a rig of ``task`` may run toward, the others). A goal of unknown task is offered."""
    if task is None:
        return list(goals), []
    mine = [g for g in goals if g.task in (None, task)]
    return mine, [g for g in goals if g.task not in (None, task)]


def goal_of_image(path: Path) -> Goal | None:
    """The stored goal whose image ``path`` is (``NAME.png`` or ``NAME_48x64.png`` beside its
    ``NAME.json``), as :meth:`GoalStore.get` reads it; None for any other image file."""
    path = Path(path)
    stem = path.stem[: -len(MODEL_SUFFIX)] if path.stem.endswith(MODEL_SUFFIX) else path.stem
    if path.suffix.lower() != ".png" or not (path.parent / f"{stem}.json").is_file():
        return None
    try:
        return GoalStore(path.parent).get(stem)
    except RecordingError:  # not a valid goal name, or its sidecar is refused: a plain image then
        return None


def capture_truth(rig) -> dict | None:
    """What a simulated rig knows now, for a goal's sidecar (None on hardware)."""
    if rig is None or not rig.is_simulated:
        return None
    gt = rig.ground_truth()
    out = truth_dict(gt)
    out["object_pos_mm"] = [round(float(v), 4) for v in gt.object_pos_mm]
    out["object_quat"] = [round(float(v), 6) for v in gt.object_quat]
    return out


def _numbers(value, n: int) -> list[float] | None:
    """``value`` when it is a list of ``n`` finite numbers (bools excluded), else None."""
    if (isinstance(value, list) and len(value) == n
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        return [float(v) for v in value]
    return None


def truth_from_sidecar(value) -> dict | None:
    """A sidecar's ``truth``, keeping only well-formed fields (a hand-edited one must not break a run)."""
    if not isinstance(value, dict):
        return None
    face = value.get("die_top_face")
    force = value.get("force_n")
    return {"centroid_mm": _numbers(value.get("centroid_mm"), 2),
            "die_top_face": face if isinstance(face, int) and not isinstance(face, bool) else None,
            "stick_deflection_deg": _numbers(value.get("stick_deflection_deg"), 2),
            "force_n": float(force) if isinstance(force, (int, float)) and math.isfinite(force) else None,
            "object_pos_mm": _numbers(value.get("object_pos_mm"), 3),
            "object_quat": _numbers(value.get("object_quat"), 4)}


def describe_truth(goal: Goal) -> str:
    """One line on what a goal's runs can be scored by."""
    t = goal.truth
    if not t:
        why = "uploaded" if goal.source == "upload" else "captured without a simulator"
        return f"no ground truth ({why}): its runs report the image MSE, not mm"
    parts = []
    if t.get("centroid_mm") is not None:
        parts.append("contact centre ({:+.2f}, {:+.2f}) mm".format(*t["centroid_mm"]))
    else:
        parts.append("no contact")
    if t.get("die_top_face") is not None:
        parts.append(f"die face {t['die_top_face']} on top")
    if t.get("stick_deflection_deg") is not None:
        parts.append("stick deflection ({:+.1f}, {:+.1f})°".format(*t["stick_deflection_deg"]))
    return "ground truth: " + ", ".join(parts)


def decode_goal_image(content: bytes, filename: str, native_size: tuple[int, int]) -> tuple[np.ndarray, list[str]]:
    """Validate an uploaded goal image; returns (RGB uint8 at ``native_size``, warnings).

    The size in bytes and in pixels is checked before anything is decoded
    (:func:`tactile_studio.imageio.decode_image`).

    Raises:
        RecordingError: empty, too large, smaller than 64x48 px, not an image, grayscale, transparent,
            or undecodable.
    """
    rgb = imageio.decode_image(content, repr(filename), max_bytes=MAX_UPLOAD_BYTES, max_pixels=MAX_UPLOAD_PIXELS)
    if rgb.shape[1] < MIN_GOAL_WIDTH or rgb.shape[0] < MIN_GOAL_HEIGHT:
        raise RecordingError(f"{filename!r} is {rgb.shape[1]}x{rgb.shape[0]} px; a goal image must be at least "
                             f"{MIN_GOAL_WIDTH}x{MIN_GOAL_HEIGHT} px (the model's image): a smaller one holds less "
                             "than the model compares")
    warnings = []
    h, w = native_size
    if rgb.shape[:2] != (h, w):
        warnings.append(f"{filename!r} is {rgb.shape[1]}x{rgb.shape[0]}, the sensor's frames are {w}x{h}: resized")
        interp = cv2.INTER_AREA if rgb.shape[0] > h else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (w, h), interpolation=interp)
    return rgb, warnings


def _write_json(path: Path, data: dict) -> None:
    atomic_write_bytes(path, lambda f: f.write(json.dumps(data, indent=2).encode()))


class GoalStore:
    """The goals folder: save, list, load, rename, delete (to the trash) and restore."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def paths(self, name: str) -> tuple[Path, Path, Path]:
        """(native PNG, model PNG, sidecar) of goal ``name``, always directly inside the folder
        (the name is checked first: RecordingError for a bad one)."""
        name = self.check_name(name)
        return (self.folder / f"{name}.png", self.folder / f"{name}{MODEL_SUFFIX}.png", self.folder / f"{name}.json")

    @staticmethod
    def check_name(name: str) -> str:
        """A goal name as typed, captured or found as a file stem: one plain file name, no path."""
        name = name.strip() if isinstance(name, str) else ""
        if not NAME_RE.match(name) or name.endswith(MODEL_SUFFIX):
            raise RecordingError(f"goal name {name!r}: use 1-64 letters, digits, '-', '_' or '.', starting with a "
                                 "letter or digit")
        return name

    def check_free(self, name: str) -> str:
        """``name`` checked (:meth:`check_name`) and taken by no goal (nor a stray image); else RecordingError."""
        native, _, sidecar = self.paths(name)
        if sidecar.exists() or native.exists():
            raise RecordingError(f"a goal named {name!r} exists already in {self.folder}; choose another name "
                                 "(goals are never overwritten)")
        return self.check_name(name)

    def is_free(self, name: str) -> bool:
        """Whether ``name`` is a valid goal name that no goal (or stray image) in the folder uses."""
        try:
            self.check_free(name)
        except RecordingError:
            return False
        return True

    def next_name(self) -> str:
        taken = {g.name for g in self.list()}
        i = len(taken) + 1
        while f"goal-{i:03d}" in taken:
            i += 1
        return f"goal-{i:03d}"

    def save(self, frame: np.ndarray, *, name: str | None = None, position_mm=None, rig: str = "",
             source: str = "capture", task: str | None = None, truth: dict | None = None) -> Goal:
        """Write a goal (native PNG, 48x64 PNG, JSON sidecar); refuses to overwrite.

        Args:
            frame: RGB uint8 (H, W, 3), the sensor's native frame.
            task: the rig's task (default: the one a ``sim:*`` ``rig`` names).
            truth: :func:`capture_truth` of a simulated rig at the frame.
        """
        name = self.check_free(name or self.next_name())
        native, small, sidecar = self.paths(name)
        pos = None if position_mm is None else tuple(round(float(v), 4) for v in position_mm)
        goal = Goal(name=name, position_mm=pos, time=datetime.now(timezone.utc).astimezone().isoformat(timespec="seconds"),
                    rig=rig, source=source, task=task or task_of_spec(rig), truth=truth)
        imageio.write_png(native, frame)
        imageio.write_png(small, to_model_image(frame))
        _write_json(sidecar, {"name": goal.name, "position_mm": None if pos is None else list(pos),
                              "time": goal.time, "rig": goal.rig, "source": goal.source, "task": goal.task,
                              "truth": goal.truth})
        return goal

    def upload_name(self, filename: str) -> str | None:
        """The goal name an upload takes from its file name, when that is a free, valid name."""
        stem = re.sub(r"[^A-Za-z0-9_.-]", "-", Path(filename).stem).strip("-.")[:48]
        return stem if self.is_free(stem) else None

    def save_upload(self, content: bytes, filename: str, native_size: tuple[int, int], *, rig: str = "",
                    name: str | None = None, task: str | None = None) -> tuple[Goal, list[str]]:
        """Validate and save an uploaded image as a goal; returns (goal, warnings)."""
        frame, warnings = decode_goal_image(content, filename, native_size)
        return self.save(frame, name=name or self.upload_name(filename), rig=rig, source="upload",
                         task=task), warnings

    def scan(self) -> tuple[list[Goal], list[Skipped]]:
        """The goals in the folder (oldest first) and the sidecars that were refused, with why.

        A goal is ``NAME.json`` + ``NAME.png`` with a valid ``NAME``; the name is the file
        stem, whatever the sidecar says.
        """
        goals, skipped = [], []
        for sidecar in sorted(self.folder.glob("*.json")):
            if sidecar.name.startswith("."):
                continue  # a writer's temporary file
            try:
                name = self.check_name(sidecar.stem)
                data = read_json_object(sidecar)
                if not (self.folder / f"{name}.png").is_file():
                    raise RecordingError(f"its image {name}.png is missing")
            except RecordingError as exc:
                skipped.append(Skipped(sidecar, str(exc)))
                continue
            if data.get("name", name) != name:
                log.warning("goal %s: its sidecar says name %r; the goal is %r (its file name)",
                            sidecar.name, data.get("name"), name)
            rig = str(data.get("rig", ""))
            task = data.get("task") if isinstance(data.get("task"), str) and data.get("task") else task_of_spec(rig)
            pos = _numbers(data.get("position_mm"), 3)  # informational: three finite numbers, else None
            goals.append(Goal(name=name, position_mm=None if pos is None else tuple(pos),  # type: ignore[arg-type]
                              time=str(data.get("time", "")), rig=rig,
                              source=str(data.get("source", "capture")), task=task,
                              truth=truth_from_sidecar(data.get("truth"))))
        return sorted(goals, key=lambda g: (g.time, g.name)), skipped

    def list(self) -> list[Goal]:
        return self.scan()[0]

    def get(self, name: str) -> Goal | None:
        """The goal named ``name`` (its sidecar read as :meth:`scan` reads it), or None."""
        name = self.check_name(name)
        return next((g for g in self.list() if g.name == name), None)

    def load(self, name: str, *, model: bool = False) -> np.ndarray:
        """The goal's image, RGB uint8: native, or the 48x64 model image."""
        native, small, _ = self.paths(name)
        return imageio.read_image(small if model else native)

    def rename(self, old: str, new: str) -> Goal:
        """Rename goal ``old`` (its files inside the folder) to ``new``; RecordingError if either name is bad."""
        new = self.check_name(new)
        src, dst = self.paths(old), self.paths(new)
        if not src[2].is_file():
            raise RecordingError(f"no goal named {old!r}")
        if dst[2].exists() or dst[0].exists():
            raise RecordingError(f"a goal named {new!r} exists already")
        try:
            data = read_json_object(src[2])
        except RecordingError:
            data = {}  # the sidecar is rewritten below anyway
        data["name"] = new
        for a, b in zip(src[:2], dst[:2], strict=True):
            if a.exists():
                a.rename(b)
        _write_json(dst[2], data)
        src[2].unlink()
        return next(g for g in self.list() if g.name == new)

    @property
    def trash(self) -> Path:
        """Where deleted goals go: ``goals/.trash/<stamp>-<name>/`` holds one goal's three files."""
        return self.folder / TRASH_DIR

    def delete(self, name: str) -> str:
        """Move goal ``name`` to the trash (nothing is lost: :meth:`restore` brings it back); returns
        the trash entry's id. Only its three files inside the folder move, each by one rename.

        The sidecar moves first, so the goal leaves the listing in one step; an interrupted delete
        leaves at most a stray image, never half a goal listed.
        """
        paths = self.paths(name)
        if not paths[2].is_file():
            raise RecordingError(f"no goal named {name!r}")
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
        entry = self.trash / f"{stamp}-{paths[2].stem}"
        entry.mkdir(parents=True)
        for p in (paths[2], paths[0], paths[1]):
            if p.exists():
                p.rename(entry / p.name)
        return entry.name

    def trashed(self) -> list[str]:
        """The trash's entries (ids for :meth:`restore`), newest first."""
        if not self.trash.is_dir():
            return []
        return sorted((p.name for p in self.trash.iterdir() if p.is_dir()), reverse=True)

    def restore(self, entry_id: str) -> Goal:
        """Bring a deleted goal back from the trash under its own name.

        The images move first and the sidecar last, so the goal reappears whole in one step.

        Raises:
            RecordingError: no such entry, or a goal of that name exists again (the entry stays in the trash).
        """
        if not TRASH_ID_RE.match(entry_id or "") or not (self.trash / entry_id).is_dir():
            raise RecordingError(f"nothing to restore: no deleted goal {entry_id!r} in {self.trash}")
        entry = self.trash / entry_id
        name = entry_id.split("-", 1)[1]
        native, small, sidecar = self.paths(name)
        if sidecar.exists() or native.exists():
            raise RecordingError(f"a goal named {name!r} exists again; rename it, then undo the delete "
                                 f"(the deleted one stays in {entry})")
        for p in (native, small, sidecar):
            if (entry / p.name).exists():
                (entry / p.name).rename(p)
        entry.rmdir()
        goal = self.get(name)
        if goal is None:
            raise RecordingError(f"the goal {name!r} came back from the trash but cannot be read")
        return goal


def move_for_capture(rig: Rig, at_mm) -> np.ndarray:
    """Move the sensor to ``at_mm`` (x, y, z) through the contact guard: up first where the target
    is higher, then across, then down, so the sensor does not drag over the object on the way.

    Returns:
        Where the stage is now, (3,) mm.

    Raises:
        ConfigError: ``at_mm`` lies outside the travel box (nothing moved); the message names the box.
        ContactLimitError: the guard stopped the descent (the gel would be pressed too hard).
    """
    lim = rig.stage.limits
    try:
        target = lim.check(at_mm)
    except ValueError as exc:  # StageLimitError: which axis, and its limits
        axes = zip("xyz", (lim.x_mm, lim.y_mm, lim.z_mm), strict=True)
        box = ", ".join(f"{a} {lo:g} to {hi:g}" for a, (lo, hi) in axes)
        raise ConfigError(f"cannot capture at {tuple(float(v) for v in np.ravel(at_mm))} mm: {exc}; the travel "
                          f"box of {rig.spec} is {box} mm") from None
    stage = guarded_stage(rig)
    here = np.asarray(stage.position_mm, dtype=float)
    z_safe = max(here[2], target[2])
    for waypoint in ((here[0], here[1], z_safe), (target[0], target[1], z_safe), tuple(target)):
        if not np.allclose(stage.position_mm, waypoint, atol=1e-6):
            stage.move_to(*waypoint)
    return np.asarray(stage.position_mm, dtype=float)


def press_for_capture(rig: Rig, depth_mm: float, *, run_config: RunConfig | None = None) -> float:
    """Lower the sensor until contact (the runs' contact test: the load cell, else the image), then
    press ``depth_mm`` deeper, all through the contact guard.

    Returns:
        The z of first contact, mm.

    Raises:
        ConfigError: ``depth_mm`` is negative or not finite, or would leave the travel box.
        RecordingError: no contact down to the bottom of the travel.
        ContactLimitError: the guard stopped the press (the gel would be pressed too hard).
    """
    if not (isinstance(depth_mm, (int, float)) and math.isfinite(depth_mm) and depth_mm >= 0):
        raise ConfigError(f"the press depth must be a finite number of mm >= 0 (0 = just touching), got {depth_mm!r}")
    cfg = run_config or RunConfig()
    stage = guarded_stage(rig, cfg)
    touching = contact_test(rig, force_n=cfg.contact_force_n, deviation_levels=cfg.contact_deviation)
    z_contact = lower_until_contact(stage, touching, feed_mm_min=PROBE_FEED_MM_MIN)
    if z_contact is None:
        raise RecordingError(f"no contact found down to z={stage.limits.z_mm[0]:g} mm (the bottom of the travel): "
                             "is the object under the sensor?")
    z_target, z_min = z_contact - depth_mm, stage.limits.z_mm[0]
    if z_target < z_min:
        raise ConfigError(f"pressing {depth_mm:g} mm past first contact (z {z_contact:.3f} mm) would go to z "
                          f"{z_target:.3f} mm, below the travel box (z from {z_min:g} mm); press at most "
                          f"{z_contact - z_min:.2f} mm here")
    if depth_mm > 0:
        stage.move_to(*stage.position_mm[:2], z_target)
    return z_contact


def capture_goal(rig: Rig, store: GoalStore, *, name: str | None = None, at_mm=None,
                 press_mm: float | None = None) -> Goal:
    """Capture the sensor's frame as a goal, with the simulator's truth where the rig knows it.

    Args:
        name: the goal's name (default goal-001, goal-002, ...); a taken one is refused before anything moves.
        at_mm: move to (x, y, z) mm first (:func:`move_for_capture`)...
        press_mm: ...or press this far past first contact first (:func:`press_for_capture`).

    Raises:
        RecordingError: the name is invalid or taken; no contact was found.
        ConfigError: a target outside the travel box, or both ``at_mm`` and ``press_mm``.
        ContactLimitError: the guard stopped a move.
    """
    if at_mm is not None and press_mm is not None:
        raise ConfigError("give a position to move to or a depth to press, not both")
    if name:
        name = store.check_free(name)
    if at_mm is not None:
        move_for_capture(rig, at_mm)
    elif press_mm is not None:
        press_for_capture(rig, press_mm)
    frame = rig.sensor.read()
    truth = capture_truth(rig)  # right after the frame: what the simulator knew there
    return store.save(frame, name=name or None, position_mm=rig.stage.position_mm, rig=rig.spec,
                      task=rig.task, truth=truth)
