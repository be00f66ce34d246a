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
``plot``        optional ``{"title", "x", "y"}``: a live curve (cost per step)
``curves``      optional ``{"title", "log_y", "series": [{"label", "x", "y", "markers"}]}`` (training loss)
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
from dataclasses import dataclass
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


def train_verdict(report: dict) -> str:
    """One plain sentence on a trained model against copying the last frame, from ``eval.json``'s report."""
    mse, copy = report["per_step_mse"], report["per_step_copy_last"]
    n, ratio = len(mse), float(report["ratio_last_step"])
    if not math.isfinite(ratio):
        return f"no comparison with copy-last-frame: copying the last frame is exact at step {n} on these episodes"
    figures = f"held-out MSE at step {n} is {ratio:.2f}x copy-last ({mse[-1]:.2e} vs {copy[-1]:.2e})"
    if ratio < 1.0:
        return f"beats copy-last-frame: {figures}"
    return f"does not beat copy-last-frame: {figures}; train longer, or on more episodes"


def make_train_job(dataset_dir: Path, model_dir: Path, *, steps: int | None = None, config: str | None = None,
                   resume: bool = False) -> Job:
    """Training the action-conditioned predictor on one dataset into ``model_dir``.

    Calls :func:`tactile_studio.model.train.train`, the function behind ``tactile-studio
    train``, with its :class:`~tactile_studio.model.train.TrainConfig` defaults for what is
    not given. Training does not touch the stage, so it may run while someone jogs.

    Progress: ``curves`` from the first report on (every 10 steps: the training loss, the
    mean of the last 10 steps; at each validation: the held-out loss), then, at the end,
    a verdict against copying the last frame (:func:`train_verdict`, also the result's
    ``verdict``). A cancelled run keeps its checkpoint and skips the evaluation.

    Args:
        dataset_dir: made by collection.
        model_dir: ``recordings/models/<name>``; refused when it exists, unless ``resume``.
        steps: total optimizer steps (a resume continues to this many); None: TrainConfig's.
        config: the predictor, ``fast`` or ``paper`` (or ``tiny``, tests); None: TrainConfig's.
        resume: continue the checkpoint in ``model_dir`` (same config and dataset).

    Raises:
        ConfigError: ``model_dir`` exists and ``resume`` is off, or there is nothing to resume.
    """
    from tactile_studio.model.evaluate import write_report
    from tactile_studio.model.train import TrainConfig, TrainProgress, train

    defaults = TrainConfig()
    steps = defaults.steps if steps is None else int(steps)
    config = config or defaults.config
    # validate at least ~10 times in a short run, so the held-out curve has points; 250 (the CLI's) in a long one
    cfg = TrainConfig(config=config, steps=steps, val_every=max(1, min(defaults.val_every, steps // 10)))
    model_dir, dataset_dir = Path(model_dir), Path(dataset_dir)
    name = model_dir.name
    if resume and not (model_dir / "model.pt").is_file():
        raise ConfigError(f"nothing to resume: models/{name} holds no model.pt; untick Resume to train a new model")
    if not resume and model_dir.exists():
        raise ConfigError(f"models/{name} already exists: tick Resume to continue it, or give another model name")

    def run(progress: Callable[[dict], None], cancel) -> dict:
        train_x: list[int] = []
        train_y: list[float] = []

        def curves(history) -> dict:
            earlier = [(h[0], h[1]) for h in history if not train_x or h[0] < train_x[0]]  # a resumed run's past
            return {"title": f"loss ({config} on {dataset_dir.name})", "log_y": True, "series": [
                {"label": "training", "x": [h[0] for h in earlier] + train_x,
                 "y": [h[1] for h in earlier] + train_y},
                {"label": "validation (held out)", "x": [h[0] for h in history], "y": [h[2] for h in history],
                 "markers": True}]}

        def on_progress(p: TrainProgress) -> None:
            train_x.append(p.step)
            train_y.append(p.loss)
            last_val = f", validation {p.history[-1][2]:.2e} (step {p.history[-1][0]})" if p.history else ""
            progress({"fraction": p.step / p.steps, "eta_s": p.eta_s,
                      "text": f"step {p.step}/{p.steps}, loss {p.loss:.2e}{last_val}", "curves": curves(p.history)})

        progress({"fraction": 0.0, "eta_s": None, "curves": curves([]),
                  "text": f"reading {dataset_dir.name} and building the {config} model"})
        with _torch_threads_for_planning():  # 1 thread on 2 cores: 2 made 10 tiny steps 11x slower here
            final = train(dataset_dir, model_dir, cfg, resume=resume, progress=on_progress, cancel=cancel)
            result = {"model": str(model_dir), "steps": final.step, "val_loss": final.val_loss,
                      "elapsed_s": final.elapsed_s, "verdict": None}
            if cancel.is_set():
                progress({"fraction": final.step / steps, "eta_s": None, "curves": curves(final.history),
                          "text": f"stopped at step {final.step}; models/{name}/model.pt kept (Resume continues it)"})
                return result
            progress({"fraction": 1.0, "eta_s": None, "curves": curves(final.history),
                      "text": f"step {final.step}/{steps}: evaluating on held-out episodes"})
            report = write_report(model_dir, dataset_dir, final)  # eval.json + strip.png for the Review panel
        result.update(verdict=train_verdict(report), ratio_last_step=report["ratio_last_step"])
        progress({"fraction": 1.0, "eta_s": 0.0, "curves": curves(final.history),
                  "text": f"models/{name}: {result['verdict']}"})
        return result

    return Job(name=f"train {config} on {dataset_dir.name} -> models/{name}", run=run, uses_hardware=False,
               kind="train")


BUNDLED = "bundled"  # the Jobs panel's model choice: the bundled model of the rig's task
LIVE_COLS = 3  # tiles per row of the live strip: ~120 px each at the panel's width, labels readable
LIVE_ACTUAL_FRAMES = LIVE_COLS  # the real frames so far: the newest row of them


def model_choices(models_dir: Path, task: str | None = None) -> list[str]:
    """What the Jobs panel offers as the MPC model: ``bundled`` plus the trained model directories;
    with ``task``, only those trained on that task (or whose task is not recorded)."""
    from tactile_studio.studio.workspace import model_task

    folder = Path(models_dir)
    trained = sorted(p.name for p in folder.iterdir() if (p / "model.pt").is_file()) if folder.is_dir() else []
    if task is not None:
        trained = [name for name in trained if model_task(folder / name) in (None, task)]
    return [BUNDLED, *trained]


def resolve_mpc_model(model, task: str | None, level: str | None = None) -> str | Path:
    """``model`` as :func:`tactile_studio.model.checkpoint.load_predictor` takes it.

    None or ``"bundled"``: the bundled model of ``task`` for the simulator ``level`` (None:
    hardware or the bench level); else a model directory (holding ``model.pt``) or a
    checkpoint path. ConfigError when there is no such file.
    """
    from tactile_studio.model.checkpoint import BUNDLED as BUNDLED_NAMES
    from tactile_studio.model.checkpoint import bundled_name, resolve_model

    if model is None or model == BUNDLED:
        name = bundled_name(task or "ball", level)
        if name not in BUNDLED_NAMES:
            raise ConfigError(f"no bundled model for the {name!r} task: train one (Jobs > Train model) and choose it")
        if not resolve_model(name).is_file():
            raise ConfigError(f"the bundled {name} model is not shipped yet: train one (Jobs > Train model) "
                              "and choose it under Model, or run the centroid baseline")
        return name
    from tactile_studio.studio.workspace import model_task

    path = resolve_model(Path(model))
    if not path.is_file():
        raise ConfigError(f"no model at {path}: train one first (Jobs > Train model)")
    trained_on = model_task(path.parent)
    if task is not None and trained_on is not None and trained_on != task:
        raise ConfigError(f"{Path(model).name} was trained on the {trained_on} task; this rig's task is {task}: "
                          f"choose a {task} model (or the bundled one)")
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


@dataclass(frozen=True)
class RunGoal:
    """A goal as a run takes it: the image, what the studio knows of it, and its ground truth."""

    image: np.ndarray  # RGB uint8 (H, W, 3)
    info: dict  # name, source, task, rig, time: the run's ``info["goal"]``
    truth: dict | None  # the simulator's truth at capture (the goal's sidecar), None when unknown


def load_run_goal(rig, goal_path: Path) -> RunGoal:
    """The goal at ``goal_path`` with its sidecar (a studio goal), for a run on ``rig``.

    Raises:
        ConfigError: the goal belongs to another task than the rig's (a ball goal on the stick),
            or the image cannot be a frame of this sensor.
        RecordingError: the image is missing or refused.
    """
    from tactile_studio.errors import RecordingError
    from tactile_studio.studio.goals import GoalStore

    goal_path = Path(goal_path)
    image = _load_goal(rig, goal_path)
    try:
        goal = GoalStore(goal_path.parent).get(goal_path.stem)
    except RecordingError:  # not a studio goal's file name: a plain image, no sidecar
        goal = None
    if goal is None:
        return RunGoal(image, {"name": goal_path.stem, "source": "file", "task": None, "rig": None, "time": None},
                       None)
    if goal.task is not None and rig.task is not None and goal.task != rig.task:
        raise ConfigError(f"goal {goal.name!r} was made on {goal.rig or 'another rig'} (the {goal.task} task); "
                          f"this rig is {rig.spec} (the {rig.task} task): choose a {rig.task} goal in the Goals tab")
    info = {"name": goal.name, "source": goal.source, "task": goal.task, "rig": goal.rig, "time": goal.time}
    return RunGoal(image, info, goal.truth)


def _outcome_text(metrics: dict, goal_truth: dict | None) -> str:
    """``, L2 0.12 mm, die face 7 (goal 7): success`` -- the task units of a finished run."""
    text = ""
    if metrics.get("l2_mm") is not None:
        text += f", L2 {metrics['l2_mm']:.2f} mm"
    else:
        text += ", no L2 in mm (the goal has no ground truth)" if not goal_truth else ", no L2 in mm (no contact)"
    if metrics.get("success") is not None:
        face = (metrics.get("final_truth") or {}).get("die_top_face")
        text += f", die face {face} (goal {goal_truth['die_top_face']}): {'success' if metrics['success'] else 'missed'}"
    if metrics.get("deflection_err_deg") is not None:
        text += f", stick deflection off by {metrics['deflection_err_deg']:.1f} deg"
    return text


def _run_toward_goal(rig, controller, goal: RunGoal, *, steps: int, run_dir: Path, seed: int, label: str,
                     progress: Callable[[dict], None], cancel: threading.Event, cost_title: str) -> dict:
    """The body shared by the MPC and centroid jobs: run, report every step, write the run.

    The goal's ground truth (captured on the simulator) goes to :func:`run_episode`, so the run
    is scored in mm (and die success) by the benchmark's own :func:`final_metrics`.
    """
    from tactile_studio.control.episode import RunConfig, run_episode, write_run
    from tactile_studio.rig import MODEL_SIZE, to_model_image
    from tactile_studio.studio.live import difference_view
    from tactile_studio.studio.strips import PANEL_SCALE, frames_grid, hstack, thinned, tile, titled, vstack
    from tactile_studio.studio.workspace import goal_digest

    goal_small = to_model_image(goal.image, MODEL_SIZE)
    actual: list[np.ndarray] = []  # model-size real frames, one per step (the frame each step saw)
    cost_x: list[int] = []
    cost_y: list[float] = []
    t0 = time.perf_counter()
    scale = PANEL_SCALE

    def strip(current, predicted, now: str = "now") -> np.ndarray:
        # rows of three: goal | now | difference; the plan thinned to three (t+5, t+10, t+15 of 15); the last real frames
        small = to_model_image(current, MODEL_SIZE)
        head = hstack([tile(goal_small, scale=scale, label="goal"), tile(small, scale=scale, label=now),
                       tile(difference_view(small, goal_small), scale=scale, label="|now - goal| x4")], gap_px=8)
        rows = [head]
        if predicted is not None and len(predicted):
            shown, ahead = thinned(list(predicted), LIVE_COLS)
            rows += titled("the best plan's predicted frames", hstack(
                [tile(p, scale=scale, label=f"plan t+{k}") for k, p in zip(ahead, shown, strict=True)], gap_px=8),
                width=head.shape[1])
        if actual:
            recent = actual[-LIVE_ACTUAL_FRAMES:]
            rows += titled("the last real frames", frames_grid(
                recent, scale=scale, cols=LIVE_COLS, gap_px=8, first_index=len(actual) - len(recent)),
                width=head.shape[1])
        return vstack(rows, gap_px=8)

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
        record = run_episode(proxy, marked, goal.image, config=RunConfig(steps=steps),
                             rng=np.random.default_rng([seed, 1]), goal_truth=goal.truth, progress=on_step,
                             cancel=cancel)
    except _RunStopped:
        return {"run": None, "cancelled": True}
    if cancel.is_set():
        _lift(rig)
    record.info.update({"seed": seed, "studio": True, "cancelled": bool(record.info.get("cancelled")
                                                                        or cancel.is_set()),
                        "goal": goal.info, "goal_digest": goal_digest(record.goal_model)})
    if record.metrics.get("l2_mm") is None and goal.truth is None and goal.info.get("source") == "upload":
        record.metrics["l2_missing"] = (f"goal {goal.info['name']!r} was uploaded: an uploaded image has no ground "
                                        "truth, so this run reports the image MSE, not mm")
    run_dir = write_run(_free_run_dir(run_dir), record)
    final = record.arrays["frames"][-1]
    actual.append(final)
    mse = record.metrics.get("mse")
    text = (f"{record.steps} steps, final image MSE {mse:.5f}{_outcome_text(record.metrics, goal.truth)}; "
            f"wrote runs/{run_dir.name}")
    info = {"fraction": record.steps / steps, "eta_s": 0.0, "text": text,
            "strip": strip(final, None, "final")}
    if len(cost_x) >= 2:
        info["plot"] = {"title": cost_title, "x": list(cost_x), "y": list(cost_y)}
    progress(info)
    return {"run": str(run_dir), "steps": record.steps, "mse": mse, "l2_mm": record.metrics.get("l2_mm"),
            "success": record.metrics.get("success"), "goal": goal.info["name"], "cancelled": record.info["cancelled"]}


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
    spec = resolve_mpc_model(model, rig.task, getattr(rig, "level", None))
    goal = load_run_goal(rig, goal_path)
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
    return Job(name=f"MPC {steps} steps toward {goal.info['name']} ({model_name}, CEM {cem_samples}x{cem_iters}"
                    f"{refined})", run=run, uses_hardware=True, kind="mpc")


def make_centroid_job(rig, goal_path: Path, *, steps: int, run_dir: Path, seed: int | None = None) -> Job:
    """The paper's centroid baseline toward the goal at ``goal_path``; runs and reports like
    :func:`make_mpc_job` (the strip has no plan; the plot is the centroid distance in px)."""
    from tactile_studio.control.centroid import CentroidConfig, CentroidController

    _check_rig(rig)
    if steps < 1:
        raise ConfigError(f"steps must be >= 1, got {steps}")
    goal = load_run_goal(rig, goal_path)
    seed = secrets.randbits(31) if seed is None else int(seed)

    def run(progress: Callable[[dict], None], cancel: threading.Event) -> dict:
        controller = CentroidController(CentroidConfig.for_task(rig.task, level=getattr(rig, "level", None)))
        return _run_toward_goal(rig, controller, goal, steps=steps, run_dir=run_dir, seed=seed, label="centroid",
                                progress=progress, cancel=cancel, cost_title="centroid distance per step (px)")

    return Job(name=f"centroid baseline {steps} steps toward {goal.info['name']}", run=run, uses_hardware=True,
               kind="centroid")
