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

Training, MPC and the centroid baseline are placeholders until their packages land:
fill in :func:`make_train_job` (issue 5), :func:`make_mpc_job` and
:func:`make_centroid_job` (issue 6) and drop their ``@not_wired`` line; the panel already
calls them with these arguments, and enables the button once the package exists and the
function is no longer marked.
"""

from __future__ import annotations

import contextlib
import importlib.util
from collections.abc import Callable
from pathlib import Path

from tactile_studio.studio.jobs import Job

TRAIN_HINT = "needs tactile_studio.model: see issue 5"
MODEL_HINT = "needs a trained model: see issue 5"
CONTROL_HINT = "needs tactile_studio.control (issue 6)"


def not_wired(fn):
    """Marks a job function that is still a placeholder; its button stays disabled."""
    fn.not_wired = True
    return fn


def _wiring_hint(fn) -> str | None:
    if getattr(fn, "not_wired", False):
        return f"not wired into the studio yet: fill in studio/job_defs.py:{fn.__name__}"
    return None


def _has(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def train_unavailable() -> str | None:
    """Why training cannot run now, or None when it can."""
    return _wiring_hint(make_train_job) if _has("tactile_studio.model") else TRAIN_HINT


def mpc_unavailable() -> str | None:
    """Why Run MPC cannot run now (the model first, then the controller), or None."""
    if not _has("tactile_studio.model"):
        return MODEL_HINT
    return _wiring_hint(make_mpc_job) if _has("tactile_studio.control") else CONTROL_HINT


def centroid_unavailable() -> str | None:
    """Why the centroid baseline cannot run now, or None."""
    return _wiring_hint(make_centroid_job) if _has("tactile_studio.control") else CONTROL_HINT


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
        return {"model": str(model_dir), "steps": final.step, "val_loss": final.val_loss,
                "elapsed_s": final.elapsed_s}

    return Job(name=f"train {config} on {Path(dataset_dir).name}", run=run, uses_hardware=False, kind="train")


@not_wired
def make_mpc_job(rig, goal_path: Path, model_dir: Path, *, steps: int, cem_samples: int, cem_iters: int,
                 run_dir: Path) -> Job:
    """Tactile MPC toward the active goal on the studio's own rig (issue 6).

    To wire it: return ``Job("MPC ...", run, uses_hardware=True, kind="mpc")`` (the runner
    then holds the hardware lock, so jogs are refused); ``run(progress, cancel)`` loads the
    goal (``control.episode.goal_from_file``), builds the MPC controller with the model in
    ``model_dir`` and the CEM settings, calls ``control.episode.run_episode(rig, controller,
    goal, config=RunConfig(steps=steps), rng=..., progress=..., cancel=cancel)``, writes
    ``run_dir`` with ``write_run`` and, every step, reports ``{"fraction", "text", "strip":
    strips.film_strip(goal, frame, predicted_frames), "plot": {"title": "cost", "x": steps,
    "y": costs}}``. The Review panel lists ``run_dir`` afterwards.
    """
    raise NotImplementedError("Run MPC is not wired into the studio yet: fill in "
                              "tactile_studio/studio/job_defs.py:make_mpc_job (issue 6)")


@not_wired
def make_centroid_job(rig, goal_path: Path, *, steps: int, run_dir: Path) -> Job:
    """The paper's centroid baseline toward the active goal (issue 6); wire like :func:`make_mpc_job`."""
    raise NotImplementedError("the centroid baseline is not wired into the studio yet: fill in "
                              "tactile_studio/studio/job_defs.py:make_centroid_job (issue 6)")
