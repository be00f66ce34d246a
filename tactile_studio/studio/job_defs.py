"""One function per job the studio can launch; each returns a :class:`~tactile_studio.studio.jobs.Job`.

A job's ``run(progress, cancel)`` calls the very function the CLI calls (collection:
:func:`tactile_studio.data.collect.collect`), reports through ``progress(dict)`` and
stops when ``cancel`` is set. The progress dict is read by the jobs panel:

==============  ============================================================
key             meaning
==============  ============================================================
``fraction``    0..1 for the progress bar
``text``        one status line
``eta_s``       seconds left, or None
``strip``       optional RGB uint8 image: the live film strip (MPC)
``plot``        optional ``{"title", "x", "y"}``: a live curve (loss, cost per step)
==============  ============================================================

The jobs: collection, training, MPC and the centroid baseline.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from tactile_studio.errors import ConfigError, TactileStudioError
from tactile_studio.studio.jobs import Job

log = logging.getLogger(__name__)

def make_collect_job(rig_spec: str, out_dir: Path, episodes: int, *, seed: int = 0, resume: bool = False,
                     lend_rig: Callable[[], contextlib.AbstractContextManager] | None = None) -> Job:
    """Data collection (the paper's random exploration) into ``out_dir``.

    Args:
        rig_spec: the rig to collect on. :func:`collect` opens its own rig from the spec: a
            simulated spec gives a separate world, so the studio's rig is untouched.
        out_dir: the dataset directory (``recordings/datasets/<name>``).
        episodes: how many episodes the dataset should hold.
        seed: the collection seed (episode i uses ``default_rng([seed, i])``).
        resume: continue an existing dataset with the same settings.
        lend_rig: for hardware, the studio's :meth:`StudioState.lend_rig`: the studio closes
            the devices so that collection can open them, and reopens them afterwards. The
            job then holds the hardware lock, so no jog can interleave.
    """
    from tactile_studio.data.collect import CollectConfig, Progress, collect

    cfg = CollectConfig(episodes=episodes, seed=seed)

    def run(progress: Callable[[dict], None], cancel) -> dict:
        def on_progress(p: Progress) -> None:
            progress({"fraction": p.done / p.total if p.total else 0.0, "eta_s": p.eta_s,
                      "text": f"{p.done}/{p.total} episodes ({p.episodes_per_s:.1f} ep/s)"})

        lent = lend_rig() if lend_rig is not None else contextlib.nullcontext()
        with lent:
            final = collect(rig_spec, Path(out_dir), cfg, workers=1, resume=resume, progress=on_progress,
                            cancel=cancel)
        return {"dataset": str(out_dir), "episodes": final.done, "total": final.total,
                "written": final.written_now, "elapsed_s": final.elapsed_s}

    return Job(name=f"collect {episodes} episodes", run=run, uses_hardware=lend_rig is not None,
               kind="collect")


def make_train_job(dataset_dir: Path, model_dir: Path, *, steps: int, config: str = "fast") -> Job:
    """Training the action-conditioned predictor on one dataset into ``model_dir``.

    Calls :func:`tactile_studio.model.train.train`, the function behind ``tactile-studio
    train``; resumes when ``model_dir`` already holds a checkpoint. Training does not touch
    the stage, so it may run while someone jogs.
    """
    from tactile_studio.model.evaluate import write_report
    from tactile_studio.model.train import TrainConfig, TrainProgress, train

    cfg = TrainConfig(config=config, steps=steps, val_every=max(1, min(250, steps // 4)))
    model_dir = Path(model_dir)

    def run(progress: Callable[[dict], None], cancel) -> dict:
        def on_progress(p: TrainProgress) -> None:
            val = f", validation {p.val_loss:.5f}" if p.val_loss is not None else ""
            progress({"fraction": p.step / p.steps, "eta_s": p.eta_s,
                      "text": f"step {p.step}/{p.steps}, loss {p.loss:.5f}{val}",
                      "plot": {"title": "validation loss", "x": [h[0] for h in p.history],
                               "y": [h[2] for h in p.history]}})

        final = train(Path(dataset_dir), model_dir, cfg, resume=(model_dir / "model.pt").exists(),
                      progress=on_progress, cancel=cancel)
        progress({"fraction": 1.0, "text": "evaluating on held-out episodes", "eta_s": None,
                  "plot": {"title": "validation loss", "x": [h[0] for h in final.history],
                           "y": [h[2] for h in final.history]}})
        write_report(model_dir, Path(dataset_dir), final)  # eval.json + strip.png for the Review panel
        return {"model": str(model_dir), "steps": final.step, "val_loss": final.val_loss,
                "elapsed_s": final.elapsed_s}

    return Job(name=f"train {config} on {Path(dataset_dir).name}", run=run, uses_hardware=False, kind="train")


BUNDLED = "bundled"  # the Jobs panel's model choice: the bundled model of the rig's task
LIVE_COLS = 5  # tiles per row of the live strip (it is shown at the panel's width)
LIVE_ACTUAL_FRAMES = LIVE_COLS  # the real frames so far: the newest row of them


def model_choices(models_dir: Path) -> list[str]:
    """What the Jobs panel offers as the MPC model: ``bundled`` plus the trained model directories."""
    folder = Path(models_dir)
    trained = sorted(p.name for p in folder.iterdir() if (p / "model.pt").is_file()) if folder.is_dir() else []
    return [BUNDLED, *trained]


def resolve_mpc_model(model, task: str | None) -> str | Path:
    """``model`` as :func:`tactile_studio.model.checkpoint.load_predictor` takes it.

    None or ``"bundled"``: the bundled model of ``task``; else a model directory (holding
    ``model.pt``) or a checkpoint path. ConfigError when there is no such file.
    """
    from tactile_studio.model.checkpoint import BUNDLED as BUNDLED_NAMES
    from tactile_studio.model.checkpoint import resolve_model

    if model is None or model == BUNDLED:
        name = task or "ball"
        if name not in BUNDLED_NAMES:
            raise ConfigError(f"no bundled model for the {name!r} task: train one (Jobs > Train model) and choose it")
        if not resolve_model(name).is_file():
            raise ConfigError(f"the bundled {name} model is not shipped yet: train one (Jobs > Train model) "
                              "and choose it under Model, or run the centroid baseline")
        return name
    path = resolve_model(Path(model))
    if not path.is_file():
        raise ConfigError(f"no model at {path}: train one first (Jobs > Train model)")
    return Path(model)


def _check_rig(rig):
    if rig is None:
        raise TactileStudioError("the rig is not open (lent to another job, or disconnected: press Unlock)")
    if rig.stage.state == "locked":
        raise TactileStudioError("the stage is stopped: press Unlock before starting a run")


def _free_run_dir(run_dir: Path) -> Path:
    """``run_dir``, or ``run_dir-2``, ``-3``... when it is taken (two runs started within a second)."""
    run_dir = Path(run_dir)
    candidate, n = run_dir, 1
    while candidate.exists():
        n += 1
        candidate = run_dir.with_name(f"{run_dir.name}-{n}")
    return candidate


class _RunStopped(TactileStudioError):
    """The job was cancelled before the run started moving."""


class _StopAwareStage:
    """The rig's stage as a run sees it: once the job is cancelled, it stops moving.

    run_episode checks ``cancel`` only at the top of a step; the action the controller
    answered meanwhile would still be sent. Once cancelled, moves are skipped (inside the
    control loop) or refused (while the run starts: the contact search would wait
    forever); a move that fails because STOP locked the stage is the expected end of a
    stopped run, not an error. That holds for every move: ``move_to``, ``move_by`` and the
    contact guard's ``move_to_watched`` (offered only where the stage has one).
    """

    def __init__(self, stage, cancel: threading.Event):
        self._stage, self._cancel = stage, cancel
        self.in_loop = False  # set by the controller wrapper at the first act()

    def __getattr__(self, name):
        attr = getattr(self._stage, name)
        if name == "move_to_watched":  # the contact guard's watched move (rig.base.WatchedStage), where the stage has one
            def move_to_watched(x: float, y: float, z: float, *, stop_when, every_mm: float) -> bool:
                arrived = self._guarded(attr, x, y, z, stop_when=stop_when, every_mm=every_mm)
                return True if arrived is None else bool(arrived)  # skipped: "arrived", as move_to returns quietly

            return move_to_watched
        return attr

    def _guarded(self, fn, *args, **kwargs):
        """``fn(*args, **kwargs)``, or None where the move was skipped or ended by STOP in the loop."""
        if self._cancel.is_set():
            if self.in_loop:
                return None
            raise _RunStopped("cancelled before the run started")
        try:
            return fn(*args, **kwargs)
        except TactileStudioError:
            # STOP locks the stage first and cancels the job right after: give it a moment
            if not self._cancel.wait(1.0):
                raise
            if not self.in_loop:
                raise _RunStopped("stopped before the run started") from None
            return None

    def move_to(self, x: float, y: float, z: float) -> None:
        self._guarded(self._stage.move_to, x, y, z)

    def move_by(self, dx: float, dy: float, dz: float) -> None:
        self._guarded(self._stage.move_by, dx, dy, dz)


class _StopAwareRig:
    """The studio's rig with a :class:`_StopAwareStage` (everything else is the rig's own)."""

    def __init__(self, rig, cancel: threading.Event):
        self._rig, self._cancel = rig, cancel
        self.stage = _StopAwareStage(rig.stage, cancel)

    def __getattr__(self, name):
        return getattr(self._rig, name)

    @property
    def is_simulated(self) -> bool:
        return self._rig.is_simulated

    def reset(self, seed=None) -> None:
        if self._cancel.is_set():
            raise _RunStopped("cancelled before the run started")
        self._rig.reset(seed)  # the simulator's reset unlocks the stage: refuse to go on after a STOP
        if self._cancel.is_set():
            raise _RunStopped("cancelled while the rig was reset")


class _LoopMarker:
    """A controller wrapper that tells the stage proxy when the control loop has begun."""

    def __init__(self, controller, stage: _StopAwareStage):
        self._controller, self._stage = controller, stage
        self.name = controller.name

    def reset(self, goal, background) -> None:
        self._controller.reset(goal, background)

    def act(self, obs):
        self._stage.in_loop = True
        return self._controller.act(obs)


def _lift(rig) -> None:
    """Lift the sensor to the start height after a cancelled run (never after STOP: the stage is locked)."""
    stage = rig.stage
    if stage.state == "locked":
        return
    here = np.asarray(stage.position_mm, dtype=float)
    top = rig.start_mm[2] if rig.start_mm is not None else stage.limits.z_mm[1]
    if top > here[2] + 1e-6:
        try:
            stage.move_to(*stage.limits.clip(np.array([here[0], here[1], top])))
        except TactileStudioError as exc:
            log.warning("could not lift the sensor after the run: %s", exc)


def _run_toward_goal(rig, controller, goal, *, steps: int, run_dir: Path, seed: int, label: str,
                     progress: Callable[[dict], None], cancel: threading.Event, cost_title: str) -> dict:
    """The body shared by the MPC and centroid jobs: run, report every step, write the run."""
    from tactile_studio.control.episode import RunConfig, run_episode, write_run
    from tactile_studio.rig import MODEL_SIZE, to_model_image
    from tactile_studio.studio.strips import every, film_strip, frames_grid, vstack

    goal_small = to_model_image(goal, MODEL_SIZE)
    actual: list[np.ndarray] = []  # model-size real frames, one per step (the frame each step saw)
    cost_x: list[int] = []
    cost_y: list[float] = []
    t0 = time.perf_counter()

    def strip(current, predicted, now: str = "now") -> np.ndarray:
        # goal | now | the plan's frames, thinned to fit one row (t+5, t+10, t+15 of 15)
        shown, ahead = [], []
        if predicted is not None and len(predicted):
            shown, ahead = every(list(predicted), math.ceil(len(predicted) / (LIVE_COLS - 2)))
        head = film_strip(goal_small, current, shown, scale=2, steps=ahead, current_label=now)
        if not actual:
            return head
        recent = actual[-LIVE_ACTUAL_FRAMES:]
        return vstack([head, frames_grid(recent, scale=2, cols=LIVE_COLS, first_index=len(actual) - len(recent))])

    def on_step(step: int, answer, frame) -> None:
        actual.append(to_model_image(frame, MODEL_SIZE))
        if answer.cost is not None and np.isfinite(answer.cost):
            cost_x.append(step)
            cost_y.append(float(answer.cost))
        done = step + 1
        per_step = (time.perf_counter() - t0) / done
        cost = "" if answer.cost is None else f", cost {answer.cost:.5f}"
        a = np.asarray(answer.action_mm, dtype=float)
        info = {"fraction": done / steps, "eta_s": per_step * (steps - done),
                "text": f"step {done}/{steps}: action ({a[0]:+.2f}, {a[1]:+.2f}, {a[2]:+.2f}) mm{cost}",
                "strip": strip(frame, answer.predicted)}
        if len(cost_x) >= 2:
            info["plot"] = {"title": cost_title, "x": list(cost_x), "y": list(cost_y)}
        progress(info)

    progress({"fraction": 0.0, "eta_s": None, "text": f"{label}: pressing into the object"})
    proxy = _StopAwareRig(rig, cancel)
    marked = _LoopMarker(controller, proxy.stage)
    try:
        record = run_episode(proxy, marked, goal, config=RunConfig(steps=steps), rng=np.random.default_rng([seed, 1]),
                             progress=on_step, cancel=cancel)
    except _RunStopped:
        return {"run": None, "cancelled": True}
    if cancel.is_set():
        _lift(rig)
    record.info.update({"seed": seed, "studio": True, "cancelled": bool(record.info.get("cancelled")
                                                                        or cancel.is_set())})
    run_dir = write_run(_free_run_dir(run_dir), record)
    final = record.arrays["frames"][-1]
    actual.append(final)
    mse = record.metrics.get("mse")
    text = f"{record.steps} steps, final image MSE {mse:.5f}; wrote runs/{run_dir.name}"
    info = {"fraction": record.steps / steps, "eta_s": 0.0, "text": text,
            "strip": strip(final, None, "final")}
    if len(cost_x) >= 2:
        info["plot"] = {"title": cost_title, "x": list(cost_x), "y": list(cost_y)}
    progress(info)
    return {"run": str(run_dir), "steps": record.steps, "mse": mse, "l2_mm": record.metrics.get("l2_mm"),
            "cancelled": record.info["cancelled"]}


@contextlib.contextmanager
def _torch_threads_for_planning():
    """One intra-op thread on machines with <= 2 cores: two threads fighting the studio's
    render thread made a rollout 6x slower here. Restored afterwards."""
    import torch

    before = torch.get_num_threads()
    if (os.cpu_count() or 1) <= 2:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _load_goal(rig, goal_path: Path) -> np.ndarray:
    from tactile_studio.control.episode import goal_from_file

    goal, warning = goal_from_file(Path(goal_path), tuple(rig.sensor.native_size))
    if warning:
        log.warning("%s", warning)
    return goal


def make_mpc_job(rig, goal_path: Path, model=None, *, steps: int, cem_samples: int, cem_iters: int,
                 run_dir: Path, refine_steps: int = 0, action_penalty: float = 0.0,
                 offset_correction: bool = False, seed: int | None = None) -> Job:
    """Tactile MPC toward the goal image at ``goal_path`` on the studio's own rig.

    The job holds the hardware lock (``uses_hardware``), so jogs are refused while it runs.
    Every step it reports the live film strip (goal | the frame the step saw | the best
    plan's predicted frames, thinned to one row, over the newest real frames) and the
    plan cost per step; at the end it writes ``run_dir`` (:func:`control.episode.write_run`),
    also when cancelled (the record says so). Cancel and STOP end the run between steps.

    Args:
        rig: the studio's open rig (:attr:`StudioState.rig`).
        goal_path: the goal image (a captured goal's native PNG).
        model: ``None`` / ``"bundled"`` (the bundled model of the rig's task), a model
            directory holding ``model.pt``, or a checkpoint path.
        steps: control steps.
        cem_samples: CEM samples per iteration; cem_iters: CEM iterations.
        refine_steps: Adam steps of gradient refinement after CEM (0: the paper's planner).
        action_penalty: control-effort penalty on the plan's squared normalised actions (0: the
            paper's pixel cost alone).
        offset_correction: add the model's static error on the frame now to its predictions
            before the cost (False: the paper's cost).
        run_dir: the run directory to create (``recordings/runs/mpc-<time>``; a suffix is
            added if it is taken).
        seed: seeds the rig's reset and CEM (default: fresh entropy, recorded in the run).
    """

    from tactile_studio.control.mpc import MPCConfig, TactileMPC
    from tactile_studio.model.checkpoint import load_predictor

    _check_rig(rig)
    if steps < 1 or cem_samples < 2 or cem_iters < 1 or refine_steps < 0:
        raise ConfigError(f"steps, CEM samples, iterations and refinement steps must be >= 1, 2, 1, 0; "
                          f"got {steps}, {cem_samples}, {cem_iters}, {refine_steps}")
    spec = resolve_mpc_model(model, rig.task)
    goal = _load_goal(rig, goal_path)
    seed = secrets.randbits(31) if seed is None else int(seed)
    base = MPCConfig()
    config = base.overridden(refine_steps=int(refine_steps), action_penalty=float(action_penalty),
                             offset_correction=bool(offset_correction),
                             cem={"samples": int(cem_samples), "iterations": int(cem_iters),
                                  "elites": min(base.cem.elites, max(2, int(cem_samples) // 2))})
    model_name = spec if isinstance(spec, str) else Path(spec).name

    def run(progress: Callable[[dict], None], cancel: threading.Event) -> dict:
        with _torch_threads_for_planning():
            progress({"fraction": 0.0, "eta_s": None, "text": f"loading the {model_name} model"})
            predictor = load_predictor(spec, task=rig.task)
            if cancel.is_set():
                return {"run": None, "cancelled": True}
            controller = TactileMPC(predictor, config, rng=np.random.default_rng([seed, 2]),
                                    task=rig.task)
            result = _run_toward_goal(rig, controller, goal, steps=steps, run_dir=run_dir, seed=seed, label="MPC",
                                      progress=progress, cancel=cancel, cost_title="plan cost per step")
        return {**result, "model": str(spec)}

    refined = (f" + {refine_steps} gradient steps" if refine_steps else "") + \
        (f", effort penalty {action_penalty:g}" if action_penalty else "") + \
        (", offset correction" if offset_correction else "")
    return Job(name=f"MPC {steps} steps ({model_name}, CEM {cem_samples}x{cem_iters}{refined})", run=run,
               uses_hardware=True, kind="mpc")


def make_centroid_job(rig, goal_path: Path, *, steps: int, run_dir: Path, seed: int | None = None) -> Job:
    """The paper's centroid baseline toward the goal at ``goal_path``; runs and reports like
    :func:`make_mpc_job` (the strip has no plan; the plot is the centroid distance in px)."""
    from tactile_studio.control.centroid import CentroidConfig, CentroidController

    _check_rig(rig)
    if steps < 1:
        raise ConfigError(f"steps must be >= 1, got {steps}")
    goal = _load_goal(rig, goal_path)
    seed = secrets.randbits(31) if seed is None else int(seed)

    def run(progress: Callable[[dict], None], cancel: threading.Event) -> dict:
        controller = CentroidController(CentroidConfig.for_task(rig.task))
        return _run_toward_goal(rig, controller, goal, steps=steps, run_dir=run_dir, seed=seed, label="centroid",
                                progress=progress, cancel=cancel, cost_title="centroid distance per step (px)")

    return Job(name=f"centroid baseline {steps} steps", run=run, uses_hardware=True, kind="centroid")
