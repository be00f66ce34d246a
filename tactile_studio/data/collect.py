"""Autonomous data collection: the paper's random exploration, one episode at a time.

Per episode (paper, Sec. IV and appendix): reset the task; go to the start pose above the
object with a small random offset; press down until contact; take ``num_actions`` steps
of random displacements (uniform within the task's bounds on all three axes, as the paper's),
each action held for ``action_repeat`` steps, with an image at every step and the contact
guard active; lift; save. No rewards, no labels. The z moves keep to a window around first
contact (:class:`~tactile_studio.rig.contact.ZWindow`): up to a ceiling above it, so an episode
may leave the object and press again elsewhere, down to a floor below it.

The same :func:`collect` serves the CLI and the studio: it reports through a progress
callback and stops cleanly when its cancel event is set.
"""

from __future__ import annotations

import functools
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from tactile_studio.data.episodes import (
    MAX_ACTION_MM,
    MAX_ACTIONS,
    DatasetMeta,
    Episode,
    check_episode_file,
    episode_indices,
    episode_path,
    read_meta,
    remove_stale_temporaries,
    write_episode,
    write_meta,
)
from tactile_studio.data.resets import ResetHook, reset_for
from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.fileio import check_directory_path
from tactile_studio.rig import MODEL_SIZE, Rig, open_rig, to_model_image
from tactile_studio.rig.base import lift, lift_after_failure
from tactile_studio.rig.contact import ContactProtocol, ZWindow, guarded_stage, in_contact, press_to_contact
from tactile_studio.tasks import task_spec


@dataclass(frozen=True)
class CollectConfig(ContactProtocol):
    """The exploration protocol: the contact protocol's settings (shared with controller runs)
    and collection's own."""

    episodes: int = 100
    num_actions: int | None = None  # T per episode; None = the task's (15 ball/stick, 18 die)
    action_repeat: int = 3  # each random action is held for 3 steps, an image every step
    save_native: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise ConfigError(f"CollectConfig.episodes must be a positive integer, got {self.episodes!r}")
        if self.num_actions is not None and (not isinstance(self.num_actions, int)
                                             or not 1 <= self.num_actions <= MAX_ACTIONS):
            raise ConfigError(f"CollectConfig.num_actions must be an integer from 1 to {MAX_ACTIONS}, "
                              f"got {self.num_actions!r}")
        if not isinstance(self.action_repeat, int) or not 1 <= self.action_repeat <= MAX_ACTIONS:
            raise ConfigError(f"CollectConfig.action_repeat must be an integer from 1 to {MAX_ACTIONS}, "
                              f"got {self.action_repeat!r}")
        for name in ("action_xy_mm", "action_z_mm"):  # what the manifest may hold (read_meta refuses more)
            if getattr(self, name) is not None and getattr(self, name) > MAX_ACTION_MM:
                raise ConfigError(f"CollectConfig.{name} must be at most {MAX_ACTION_MM:g} mm, got {getattr(self, name)!r}")

    def for_task(self, task: str | None) -> CollectConfig:
        """This config with ``num_actions``, the z bound and the ceiling filled in from the task."""
        cfg = super().for_task(task)
        if cfg.num_actions is not None:
            return cfg
        return replace(cfg, num_actions=task_spec(task).episode_actions)


@dataclass(frozen=True)
class Progress:
    """What a collection run reports after each episode."""

    done: int  # episodes in the dataset
    total: int
    written_now: int  # episodes written by this run
    elapsed_s: float
    replaced: tuple[str, ...] = ()  # --resume: corrupt files moved to <out>/corrupt/ (and collected again), why

    @property
    def episodes_per_s(self) -> float:
        return self.written_now / self.elapsed_s if self.elapsed_s > 0 else 0.0

    @property
    def eta_s(self) -> float | None:
        rate = self.episodes_per_s
        return (self.total - self.done) / rate if rate > 0 else None


class Cancelled(Exception):
    """Raised inside an episode when the cancel event is set; the episode is dropped."""


def collect_episode(rig: Rig, cfg: CollectConfig, rng: np.random.Generator, *,
                    reset: ResetHook | None = None, cancel: threading.Event | None = None,
                    watch: Callable[[int, np.ndarray, float | None], None] | None = None) -> Episode:
    """Run one exploration episode on ``rig`` (see the module docstring) and return it.

    ``watch(step, frame, force_n)``, if given, sees every frame the episode records (native
    size; force None where the rig measures none), as it is recorded (the studio's preview).
    """
    cfg = cfg.for_task(rig.task)
    stage = guarded_stage(rig, cfg)
    limits = stage.limits
    cfg.check_travel(limits.z_mm)  # before anything moves
    (reset or reset_for(rig))(rig, rng)
    background = rig.sensor.background()
    start = rig.start_mm if rig.start_mm is not None else np.asarray(stage.position_mm)
    jitter = rng.uniform(-cfg.start_jitter_mm, cfg.start_jitter_mm, size=2)
    stage.move_to(*limits.clip(start + np.array([*jitter, 0.0])))

    try:
        return _explore(rig, cfg, rng, stage, limits, background, start, cancel, watch)
    except Exception:  # a failed or cancelled episode is dropped; lift first (never after a STOP)
        lift_after_failure(stage, start[2])
        raise


def _explore(rig, cfg, rng, stage, limits, background, start, cancel, watch=None) -> Episode:
    """The episode's body after the reset and the move to the start (see :func:`collect_episode`)."""

    def check_cancel():
        if cancel is not None and cancel.is_set():
            raise Cancelled

    # Press down until contact, then a random depth further.
    z_contact = press_to_contact(stage, lambda: in_contact(rig, background, cfg), cfg, check=check_cancel)
    window = ZWindow(z_contact, cfg, limits.z_mm)
    commanded = np.asarray(stage.position_mm, dtype=float).copy()
    commanded[2] = window.clip(z_contact - rng.uniform(*cfg.press_depth_mm))
    stage.move_to_holding_depth(*commanded)
    commanded = np.asarray(stage.position_mm, dtype=float)

    t0 = rig.clock_s()
    frames, natives, positions, times, forces, contacts, truths, actions = [], [], [], [], [], [], [], []

    def observe():
        frame = rig.sensor.read()
        frames.append(to_model_image(frame, MODEL_SIZE))
        if cfg.save_native:
            natives.append(frame)
        positions.append(np.asarray(stage.position_mm, dtype=np.float32))
        times.append(rig.clock_s() - t0)
        force = rig.force_n()
        forces.append(np.nan if force is None else force)
        contacts.append(in_contact(rig, background, cfg, frame))
        truths.append(rig.ground_truth())
        if watch is not None:
            watch(len(frames) - 1, frame, force)

    observe()
    action = np.zeros(3)
    for t in range(cfg.num_actions):
        check_cancel()
        if t % cfg.action_repeat == 0:
            action = np.array([*rng.uniform(-cfg.action_xy_mm, cfg.action_xy_mm, size=2),
                               rng.uniform(-cfg.action_z_mm, cfg.action_z_mm)])
        target = limits.clip(commanded + action)
        target[2] = window.clip(target[2])  # up to the ceiling (off the object), down to the floor
        target = stage.move_to_holding_depth(*target)
        actions.append((target - commanded).astype(np.float32))
        commanded = target
        observe()
    lift(stage, start[2])
    return _assemble(frames, natives, positions, times, forces, contacts, truths, actions)


def _assemble(frames, natives, positions, times, forces, contacts, truths, actions) -> Episode:
    optional: dict[str, np.ndarray] = {}
    if natives:
        optional["native"] = np.stack(natives)
    force = np.asarray(forces, dtype=np.float32)
    if np.isfinite(force).all():
        optional["force"] = force
    if truths[0] is not None:
        optional["truth_object_pos"] = np.stack([g.object_pos_mm for g in truths]).astype(np.float32)
        optional["truth_centroid"] = np.stack([
            g.contact_centroid_mm if g.contact_centroid_mm is not None else np.full(2, np.nan) for g in truths
        ]).astype(np.float32)
        if truths[0].die_top_face is not None:
            optional["truth_die_face"] = np.array([g.die_top_face for g in truths], dtype=np.int16)
        if truths[0].stick_deflection_deg is not None:
            optional["truth_stick_deg"] = np.stack([g.stick_deflection_deg for g in truths]).astype(np.float32)
    return Episode(images=np.stack(frames), actions=np.stack(actions).astype(np.float32),
                   positions=np.stack(positions).astype(np.float32), timestamps=np.asarray(times, dtype=np.float64),
                   contact=np.asarray(contacts, dtype=bool), optional=optional)


def episode_rng(seed: int, index: int) -> np.random.Generator:
    """Episode ``index``'s generator: the same dataset whatever the number of workers."""
    return np.random.default_rng([seed, index])


def _meta_for(rig: Rig, cfg: CollectConfig) -> DatasetMeta:
    return DatasetMeta(rig=rig.spec, task=rig.task, image_size=MODEL_SIZE,
                       native_size=tuple(rig.sensor.native_size) if cfg.save_native else None,
                       action_repeat=cfg.action_repeat,
                       action_bounds_mm=(cfg.action_xy_mm, cfg.action_xy_mm, cfg.action_z_mm),
                       num_actions=cfg.num_actions, seed=cfg.seed, z_window_mm=(-cfg.max_depth_mm, cfg.ceiling_mm))


def _check_resumable(existing: DatasetMeta, wanted: DatasetMeta, root: Path) -> None:
    if existing.z_window_mm != wanted.z_window_mm:
        old = existing.z_window_mm
        was = ("a depth band below first contact that never let go of the object (collected before lift-off)"
               if old is None else f"z from {old[0]:g} to {old[1]:g} mm around first contact")
        raise ConfigError(f"cannot resume {root}: its episodes kept {was}; this run keeps to {wanted.z_window_mm[0]:g} "
                          f"to {wanted.z_window_mm[1]:g} mm; collect into a new --out directory")
    for key in ("rig", "task", "image_size", "native_size", "action_repeat", "action_bounds_mm", "num_actions", "seed"):
        a, b = getattr(existing, key), getattr(wanted, key)
        if (list(a) if isinstance(a, tuple) else a) != (list(b) if isinstance(b, tuple) else b):
            raise ConfigError(f"cannot resume {root}: its {key} is {a!r} but this run asks for {b!r}; "
                              "use the same settings or a new --out directory")


CORRUPT_DIR = "corrupt"


def _set_aside_corrupt(root: Path, indices: list[int], meta: DatasetMeta, *, full: bool) -> list[str]:
    """Check every existing episode file; move the bad ones to ``root/corrupt/`` so they are collected again.

    Returns one line per file moved (the file and what was wrong). If every file fails
    (more than one), nothing is moved: the manifest rather than the files is likely wrong.
    """
    bad: list[tuple[Path, str]] = []
    for index in indices:
        path = episode_path(root, index)
        try:
            check_episode_file(path, meta, full=full)
        except RecordingError as exc:
            bad.append((path, str(exc)))
    if len(bad) > 1 and len(bad) == len(indices):
        raise RecordingError(f"cannot resume {root}: none of its {len(indices)} episode files fits its meta.json "
                             f"(first: {bad[0][1]}); nothing was moved: fix meta.json, move the bad files away, "
                             "or collect into a new --out directory")
    lines = []
    for path, why in bad:
        folder = root / CORRUPT_DIR
        folder.mkdir(exist_ok=True)
        dest, n = folder / path.name, 0
        while dest.exists():
            n += 1
            dest = folder / f"{path.stem}.{n}{path.suffix}"
        os.replace(path, dest)
        lines.append(f"{why} (moved to {dest.relative_to(root)}; collected again)")
    return lines


def _worker(spec: str, root: str, cfg: CollectConfig, indices: list[int], meta: DatasetMeta, queue, cancel,
            parent_pid: int) -> None:
    try:
        with open_rig(spec, seed=cfg.seed) as rig:
            for index in indices:
                if cancel.is_set() or os.getppid() != parent_pid:  # stopped, or the parent was killed
                    break
                try:
                    episode = collect_episode(rig, cfg, episode_rng(cfg.seed, index), cancel=cancel)
                except Cancelled:
                    break
                if os.getppid() != parent_pid:  # killed while this episode ran: it is the one in flight
                    break
                write_episode(Path(root), index, episode, meta)
                queue.put(("done", index))
    except BaseException as exc:  # report, so the parent can stop the run with the reason
        queue.put(("error", f"{exc.__class__.__name__}: {exc}"))
    finally:
        queue.put(("exit", None))


def collect(rig_spec: str, out_dir: Path, cfg: CollectConfig, *, workers: int = 1, resume: bool = False,
            progress: Callable[[Progress], None] | None = None, cancel: threading.Event | None = None,
            reset: ResetHook | None = None, ask: Callable[[str], None] | None = None,
            verify: bool = False, watch: Callable[[int, int, np.ndarray, float | None], None] | None = None) -> Progress:
    """Collect ``cfg.episodes`` episodes into ``out_dir``.

    Args:
        rig_spec: the rig to explore with (``sim:ball``, ..., or a rig.toml path).
        out_dir: the dataset directory; created if needed.
        cfg: the protocol.
        workers: processes collecting in parallel (simulated rigs only).
        resume: continue an existing dataset (same settings) instead of refusing to touch it. Every
            existing episode file is checked first (quickly: see
            :func:`~tactile_studio.data.episodes.check_episode_file`); bad ones are moved to
            ``out_dir/corrupt/`` and collected again (see :attr:`Progress.replaced`). ``meta.json``
            keeps its ``extra`` and any keys this version does not know.
        progress: called after every episode written.
        cancel: set it to stop after the episodes in flight are dropped.
        reset: a ready reset hook (see :mod:`tactile_studio.data.resets`); default: the rig's own,
            :func:`~tactile_studio.data.resets.reset_for` (the simulator's reset, or rig.toml's [reset]).
        ask: how that default asks a person (``kind = "prompt"``); ``ask(message)`` returns when done.
        verify: with ``resume``, decompress and check every existing file in full (slower).
        watch: ``watch(episode, step, frame, force_n)`` sees every frame as it is recorded
            (one worker only; the studio's throttled preview of a collection).

    Returns:
        The final :class:`Progress`.
    """
    root = Path(out_dir)
    cancel = cancel or threading.Event()
    if workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {workers}")
    check_directory_path(root, option="--out", what="a dataset directory (it is created if missing)")
    if root.is_dir() and not (root / "meta.json").exists() and not episode_indices(root) and any(
            not p.name.startswith(".") for p in root.iterdir()):
        raise ConfigError(f"--out {root} holds files but no dataset (no meta.json): collection writes only into a "
                          "new or empty folder, or a dataset it continues with --resume; choose another --out")
    with open_rig(rig_spec, seed=cfg.seed) as rig:
        cfg = cfg.for_task(rig.task)
        meta = _meta_for(rig, cfg)
        if workers > 1 and not rig.is_simulated:
            raise ConfigError("several workers need several rigs: use --workers 1 with hardware")
        reset = reset or reset_for(rig, ask=ask)  # before anything is written: a prompt without ask is refused
        existing = episode_indices(root)
        replaced: list[str] = []
        if (root / "meta.json").exists() or existing:
            if not resume:
                raise ConfigError(f"{root} already holds a dataset; pass --resume to continue it or choose a new --out")
            old = read_meta(root)
            _check_resumable(old, meta, root)
            meta = replace(old, episodes=0)  # the same settings, plus its extra and unknown keys
            remove_stale_temporaries(root)
            replaced = _set_aside_corrupt(root, existing, meta, full=verify)
            existing = episode_indices(root)
        todo = [i for i in range(cfg.episodes) if i not in set(existing)]
        write_meta(root, replace(meta, episodes=len(existing)))
        start = time.perf_counter()
        done = len(set(existing) & set(range(cfg.episodes)))
        state = Progress(done=done, total=cfg.episodes, written_now=0, elapsed_s=0.0, replaced=tuple(replaced))
        if progress:
            progress(state)

        def advance():
            nonlocal state
            state = replace(state, done=state.done + 1, written_now=state.written_now + 1,
                            elapsed_s=time.perf_counter() - start)
            if progress:
                progress(state)

        if workers == 1:
            for index in todo:
                if cancel.is_set():
                    break
                try:
                    seen = None if watch is None else functools.partial(watch, index)
                    episode = collect_episode(rig, cfg, episode_rng(cfg.seed, index), reset=reset, cancel=cancel,
                                              watch=seen)
                except Cancelled:
                    break
                write_episode(root, index, episode, meta)
                advance()
    if workers > 1 and todo:
        _run_workers(rig_spec, root, cfg, todo, meta, workers, cancel, advance)
    write_meta(root, replace(meta, episodes=len(episode_indices(root))))
    return state


def _run_workers(rig_spec, root, cfg, todo, meta, workers, cancel, advance) -> None:
    ctx = mp.get_context("spawn")
    queue, mp_cancel = ctx.Queue(), ctx.Event()
    procs = [ctx.Process(target=_worker, args=(rig_spec, str(root), cfg, todo[k::workers], meta, queue, mp_cancel,
                                                         os.getpid()),
                         daemon=True) for k in range(min(workers, len(todo)))]
    for p in procs:
        p.start()
    running, error = len(procs), None
    try:
        while running:
            if cancel.is_set():
                mp_cancel.set()
            try:
                kind, payload = queue.get(timeout=0.2)
            except Exception:  # queue.Empty: poll the cancel flag and the workers' health
                if not any(p.is_alive() for p in procs) and queue.empty():
                    break
                continue
            if kind == "done":
                advance()
            elif kind == "error":
                error = payload
                mp_cancel.set()
            elif kind == "exit":
                running -= 1
    finally:
        mp_cancel.set()
        for p in procs:
            p.join(timeout=30)
    if error:
        raise RecordingError(f"a collection worker failed: {error}")
