"""One function per job the studio can launch; each returns a :class:`~tactile_studio.studio.job_runner.Job`.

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
import secrets
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from tactile_studio.errors import ConfigError, TactileStudioError
from tactile_studio.studio.job_runner import Job

log = logging.getLogger(__name__)

def make_collect_job(rig_spec: str, out_dir: Path, episodes: int, *, seed: int = 0, resume: bool = False,
                     lend_rig: Callable[[], contextlib.AbstractContextManager] | None = None, watch=None) -> Job:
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
        watch: a :class:`~tactile_studio.studio.watch.CollectionWatch` that sees every frame the
            collection records (the live view's preview), from the job's start to its end.
    """
    from tactile_studio.data.collect import CollectConfig, Progress, collect

    cfg = CollectConfig(episodes=episodes, seed=seed)

    def run(progress: Callable[[dict], None], cancel) -> dict:
        def on_progress(p: Progress) -> None:
            progress({"fraction": p.done / p.total if p.total else 0.0, "eta_s": p.eta_s,
                      "text": f"{p.done}/{p.total} episodes ({p.episodes_per_s:.1f} ep/s)"})

        lent = lend_rig() if lend_rig is not None else contextlib.nullcontext()
        if watch is not None:
            watch.begin(episodes)
        try:
            with lent:
                final = collect(rig_spec, Path(out_dir), cfg, workers=1, resume=resume, progress=on_progress,
                                cancel=cancel, watch=None if watch is None else watch.observe)
        finally:
            if watch is not None:
                watch.end()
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
    from tactile_studio.control.registry import planning_threads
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
        with planning_threads():  # 1 thread on 2 cores: 2 made 10 tiny steps 11x slower here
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
    """``model`` (None or ``"bundled"``: the bundled model of the rig's task and level; else a
    model directory or a checkpoint path) as the jobs load it: the CLI's resolver
    (:func:`tactile_studio.control.registry.resolve_model`), and a trained model's recorded task
    checked before the job starts, so that a model of another task is refused at once."""
    from tactile_studio.control.registry import BUNDLED_CHOICE, resolve_model
    from tactile_studio.studio.workspace import model_task

    if model == BUNDLED:
        model = BUNDLED_CHOICE
    spec = resolve_model(model, task, level)
    if isinstance(spec, Path):
        folder = spec if spec.is_dir() else spec.parent
        trained_on = model_task(folder)
        if task is not None and trained_on is not None and trained_on != task:
            raise ConfigError(f"{spec.name} was trained on the {trained_on} task; this rig's task is {task}: "
                              f"choose a {task} model (or the bundled one)")
    return spec


def _check_rig(rig):
    if rig is None:
        raise TactileStudioError("the rig is not open (lent to another job, or disconnected: press Unlock)")
    if rig.stage.state == "locked":
        raise TactileStudioError("the stage is stopped: press Unlock before starting a run")


def make_mpc_job(rig, goal_path: Path, model=None, *, steps: int, cem_samples: int, cem_iters: int,
                 run_dir: Path, refine_steps: int = 0, action_penalty: float = 0.0,
                 offset_correction: bool = False, seed: int | None = None) -> Job:
    """Tactile MPC toward the goal image at ``goal_path`` on the studio's own rig.

    The job holds the hardware lock (``uses_hardware``), so jogs are refused while it runs.
    Every step it reports the live film strip (goal | the frame the step saw | the best
    plan's predicted frames, thinned to one row, over the newest real frames) and the
    plan cost per step; at the end it writes ``run_dir`` (:func:`control.records.write_run`),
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

    from tactile_studio.control.registry import (
        PlannerOverrides,
        build_controller,
        load_model,
        mpc_config,
        planning_threads,
    )
    from tactile_studio.studio.goal_runs import load_run_goal, run_toward_goal

    _check_rig(rig)
    if steps < 1 or cem_samples < 2 or cem_iters < 1 or refine_steps < 0:
        raise ConfigError(f"steps, CEM samples, iterations and refinement steps must be >= 1, 2, 1, 0; "
                          f"got {steps}, {cem_samples}, {cem_iters}, {refine_steps}")
    spec = resolve_mpc_model(model, rig.task, getattr(rig, "level", None))
    goal = load_run_goal(rig, goal_path)
    seed = secrets.randbits(31) if seed is None else int(seed)
    level = getattr(rig, "level", None)
    config = mpc_config("mpc", PlannerOverrides(  # the form's values, each one (the paper's planner plus them)
        samples=int(cem_samples), iterations=int(cem_iters), refine_steps=int(refine_steps),
        action_penalty=float(action_penalty), offset_correction=bool(offset_correction)))
    model_name = spec if isinstance(spec, str) else Path(spec).name

    def run(progress: Callable[[dict], None], cancel: threading.Event) -> dict:
        with planning_threads():
            progress({"fraction": 0.0, "eta_s": None, "text": f"loading the {model_name} model"})
            predictor = load_model(spec, rig.task, level)
            if cancel.is_set():
                return {"run": None, "cancelled": True}
            controller = build_controller("mpc", task=rig.task, level=level, predictor=predictor,
                                          rng=np.random.default_rng([seed, 2]), mpc=config)
            result = run_toward_goal(rig, controller, goal, steps=steps, run_dir=run_dir, seed=seed, label="MPC",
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
    from tactile_studio.control.registry import build_controller
    from tactile_studio.studio.goal_runs import load_run_goal, run_toward_goal

    _check_rig(rig)
    if steps < 1:
        raise ConfigError(f"steps must be >= 1, got {steps}")
    goal = load_run_goal(rig, goal_path)
    seed = secrets.randbits(31) if seed is None else int(seed)

    def run(progress: Callable[[dict], None], cancel: threading.Event) -> dict:
        controller = build_controller("centroid", task=rig.task, level=getattr(rig, "level", None))
        return run_toward_goal(rig, controller, goal, steps=steps, run_dir=run_dir, seed=seed, label="centroid",
                                progress=progress, cancel=cancel, cost_title="centroid distance per step (px)")

    return Job(name=f"centroid baseline {steps} steps toward {goal.info['name']}", run=run, uses_hardware=True,
               kind="centroid")


SAME_START_CONTROLLERS = ("centroid", "mpc")  # what Compare offers to run from one start (MPC: the bundled model)


def make_same_start_job(rig, goal, controllers, *, seed: int, steps: int, runs_dir: Path) -> Job:
    """Each of ``controllers`` toward ``goal``, one after the other, every run from the same start.

    Every run resets the rig from ``seed`` (as each studio run does from its own seed: the reset,
    the start jitter and the press depth), so on a simulated rig, whose reset restores all of its
    state, every run starts where the others did, and where an earlier run with that seed did.
    The runs are written as ``runs_dir/<controller>-<time>-seed<seed>`` and compare toward the
    same goal (the same image). MPC plans with the bundled model of the rig's task and the
    paper's planner (:func:`~tactile_studio.control.registry.mpc_config`).

    Args:
        rig: the studio's simulated rig.
        goal: a :class:`~tactile_studio.studio.goal_runs.RunGoal` (Compare's: the compared runs' own goal).
        controllers: names from :data:`SAME_START_CONTROLLERS`, run in this order.
        seed: the start's seed (an earlier run's, to start where it did).

    Raises:
        ConfigError: not a simulated rig (a real one cannot be put back where a run began), the
            goal's task is not the rig's, no controller or an unknown one, or steps < 1.
    """
    from datetime import datetime

    from tactile_studio.control.registry import build_controller, load_model, mpc_config, planning_threads
    from tactile_studio.studio.goal_runs import run_toward_goal

    _check_rig(rig)
    if not rig.is_simulated:
        raise ConfigError("runs from the same start need a simulated rig: a real rig cannot be reset to where "
                          "a run began")
    controllers = tuple(controllers)
    unknown = [c for c in controllers if c not in SAME_START_CONTROLLERS]
    if not controllers or unknown:
        raise ConfigError(f"choose controllers among {', '.join(SAME_START_CONTROLLERS)}; got {list(controllers)}")
    if steps < 1:
        raise ConfigError(f"steps must be >= 1, got {steps}")
    task = goal.info.get("task")
    if task is not None and rig.task is not None and task != rig.task:
        raise ConfigError(f"these runs were made on the {task} task; this rig is {rig.spec} (the {rig.task} task): "
                          f"open the studio on a {task} rig to run them again")
    seed, level = int(seed), getattr(rig, "level", None)
    stamp = f"{datetime.now():%Y%m%d-%H%M%S}"

    def run(progress: Callable[[dict], None], cancel: threading.Event) -> dict:
        runs: list[str] = []
        for k, name in enumerate(controllers):
            if cancel.is_set():
                break

            def part(info: dict, k: int = k, name: str = name) -> None:  # this run's progress as part of the job's
                progress({**info, "fraction": (k + float(info.get("fraction") or 0.0)) / len(controllers),
                          "eta_s": None, "text": f"{k + 1}/{len(controllers)} {name}: {info.get('text', '')}"})

            with planning_threads():
                if name == "mpc":
                    part({"fraction": 0.0, "text": "loading the bundled model"})
                    controller = build_controller("mpc", task=rig.task, level=level,
                                                  predictor=load_model(resolve_mpc_model(None, rig.task, level),
                                                                       rig.task, level),
                                                  rng=np.random.default_rng([seed, 2]), mpc=mpc_config("mpc"))
                else:
                    controller = build_controller(name, task=rig.task, level=level)
                result = run_toward_goal(rig, controller, goal, steps=steps, run_dir=runs_dir / f"{name}-{stamp}-seed{seed}",
                                         seed=seed, label=name, progress=part, cancel=cancel,
                                         cost_title="plan cost per step" if name == "mpc" else "centroid distance (px)")
            if result.get("run"):
                runs.append(result["run"])
        return {"runs": runs, "seed": seed, "cancelled": cancel.is_set()}

    return Job(name=f"{' and '.join(controllers)} from one start (seed {seed}) toward {goal.info.get('name')}",
               run=run, uses_hardware=True, kind="same-start")
