"""Jobs: the Jobs panel (launch collection, training and runs; watch progress; cancel).

The runner behind it (:class:`~tactile_studio.studio.job_runner.JobRunner`: one job at a
time, in a worker thread; the job states; the hardware lock for jobs that drive the stage)
is in :mod:`~tactile_studio.studio.job_runner`.

The panel's forms start from the CLI's defaults, read from the configs themselves:
training from :class:`~tactile_studio.model.train.TrainConfig` (``tactile-studio train``),
the planner's CEM from :class:`~tactile_studio.control.mpc.MPCConfig` (``tactile-studio
mpc``) and its three additions from :data:`~tactile_studio.control.MPC_PLUS`. Live curves
are pictures drawn by :mod:`tactile_studio.studio.curves`, at most every ``PLOT_EVERY_S``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from tactile_studio.errors import TactileStudioError
from tactile_studio.rig import SIM_TASKS, parse_sim_spec, sim_spec
from tactile_studio.studio.job_runner import JobRunner, JobStatus
from tactile_studio.studio.state import StudioState
from tactile_studio.wording import for_studio

TRAIN_CONFIGS = ("fast", "paper")  # the predictors offered (tiny is for tests)
PLOT_EVERY_S = 0.5  # a live plot is redrawn at most this often (each redraw is a new picture for the browser)


def format_eta(eta_s: float | None) -> str:
    if eta_s is None or not np.isfinite(eta_s):
        return "ETA --"
    eta = int(round(eta_s))
    return f"ETA {eta // 60}:{eta % 60:02d}" if eta >= 60 else f"ETA {eta} s"


def check_name(kind: str, name: str) -> str:
    """A dataset or model name as typed: one plain folder name (the goals' rule), never a path."""
    from tactile_studio.control.goals import NAME_RE

    name = name.strip() if isinstance(name, str) else ""
    if not NAME_RE.match(name):
        raise TactileStudioError(f"{kind} name {name!r}: use 1-64 letters, digits, '-', '_' or '.', starting with "
                                 "a letter or digit")
    return name


def goal_line(name: str | None) -> str:
    """What the run folder says about the goal a run would head for."""
    if name is None:
        return "**Goal:** none active: capture or select one in the Goals tab"
    return f"**Goal:** `{name}` (the active goal; change it in the Goals tab)"


def curves_plot(curves: dict):
    """The ``curves`` progress entry (see job_defs) drawn as a :class:`~tactile_studio.studio.curves.Plot`."""
    from tactile_studio.studio.curves import Series, plot_curves

    series = [Series(c.get("label", ""), c["x"], c["y"], markers=bool(c.get("markers"))) for c in curves["series"]]
    return plot_curves(series, title=curves.get("title", ""), log_y=bool(curves.get("log_y")))


def cost_plot(plot: dict):
    """The ``plot`` progress entry (one curve per step, e.g. a run's cost) on a y axis from 0."""
    from tactile_studio.studio.curves import Series, plot_curves

    return plot_curves([Series("", plot["x"], plot["y"], markers=True)], title=plot.get("title", ""),
                       y_from_zero=True)


def status_line(status: JobStatus) -> str:
    """The one-line markdown the panel shows for a status."""
    if status.state == "idle":
        return "**Job:** idle"
    text = status.progress.get("text", "")
    if status.running:
        eta = format_eta(status.progress.get("eta_s"))
        return f"**Job:** {status.name}: {status.state}; {text} {eta}".rstrip()
    tail = f"; {for_studio(status.error)}" if status.error else (f"; {text}" if text else "")
    return f"**Job:** {status.name}: {status.state}{tail}"


class JobsPanel:
    """The Jobs tab: launch collection / training / MPC, watch progress, cancel.

    Training takes a dataset, ``fast`` or ``paper``, the steps and a model name (folder
    ``models/<name>``, refused when it exists unless Resume is ticked), and shows the training
    and held-out loss live, then the verdict against copying the last frame. The run folder
    names the active goal the runs head for.
    """

    def __init__(self, gui, state: StudioState, runner: JobRunner):
        from tactile_studio.studio import job_defs

        self._defs = job_defs
        self.state = state
        self.runner = runner
        self.status_md = gui.add_markdown(status_line(runner.status))
        self.bar = gui.add_progress_bar(0.0, animated=False)
        self.cancel_button = gui.add_button("Cancel job", disabled=True, icon="player-stop")
        self.cancel_button.on_click(lambda _: self.runner.cancel())

        # First in the tab, so a run's strip is in view without scrolling (hidden until a run).
        with gui.add_folder("Film strip (live)"):
            self.strip_md = gui.add_markdown("goal | current | predicted frames appear here during a run")
            self.strip = gui.add_image(np.full((48, 64 * 3, 3), 40, np.uint8), format="png", visible=False)
            self.plot = gui.add_image(np.full((8, 8, 3), 255, np.uint8), format="png", visible=False)

        with gui.add_folder("Collect data"):
            here = parse_sim_spec(state.spec) if state.is_simulated else None
            specs = [sim_spec(task, here[1]) for task in SIM_TASKS] if here else [state.spec]  # at the studio's level
            self.collect_rig = gui.add_dropdown("Task", specs, initial_value=state.spec if state.spec in specs else specs[0],
                                                hint="simulated rigs collect in their own world; hardware uses the studio's rig")
            self.collect_episodes = gui.add_number("Episodes", 20, min=1, max=100000, step=1)
            self.collect_name = gui.add_text("Dataset", "", hint="folder under datasets/; empty: <task>-<date>-<time>")
            self.collect_button = gui.add_button("Start collection", icon="player-play")
            self.collect_button.on_click(lambda _: self._start_collect())

        from tactile_studio.model.train import TrainConfig

        train_defaults = TrainConfig()  # the CLI's defaults (tactile-studio train)
        with gui.add_folder("Train model", expand_by_default=False):
            self.train_data = gui.add_dropdown("Train on", self._datasets() or ["(no datasets)"])
            state.on("datasets", lambda _: self._refresh_datasets())
            self.train_config = gui.add_dropdown("Model config", TRAIN_CONFIGS, initial_value=train_defaults.config,
                                                 hint="fast: for a CPU, predicts at 24x32; paper: the authors' "
                                                      "SAVP at 48x64, for a GPU (slow on a CPU)")
            self.train_steps = gui.add_number("Steps", train_defaults.steps, min=1, step=1,
                                              hint="optimizer steps in all (a resumed model continues to this many)")
            self.train_name = gui.add_text("Model name", "", hint="folder under models/; empty: <dataset>-<config>")
            self.train_resume = gui.add_checkbox("Resume", False,
                                                 hint="continue the model of this name (same dataset and config)")
            self.train_button = gui.add_button("Train", icon="brain")
            self.train_button.on_click(lambda _: self._start(self._train_job))
            self.train_md = gui.add_markdown("the training and held-out loss appear here")
            self.train_plot = gui.add_image(np.full((8, 8, 3), 255, np.uint8), format="png", visible=False)

        from tactile_studio.control import MPC_PLUS
        from tactile_studio.control.mpc import MPCConfig

        cem = MPCConfig().cem  # the CLI's CEM (tactile-studio mpc); the three additions are mpc_plus's
        with gui.add_folder("Run toward the active goal"):
            self.goal_md = gui.add_markdown(goal_line(state.active_goal))
            state.on("active_goal", lambda name: self._show_goal(name))
            state.on("goals", lambda _: self._show_goal(self.state.active_goal))
            self.mpc_steps = gui.add_number("Control steps", 20, min=1, step=1)
            self.mpc_model = gui.add_dropdown("Model", job_defs.model_choices(state.models_dir, task=state.task),
                                              initial_value=job_defs.BUNDLED,
                                              hint=f"bundled: the shipped {state.task or 'ball'} model; "
                                                   "or a model trained here (models/<name>)")
            state.on("models", lambda _: self._refresh_models())
            self.cem_samples = gui.add_number("CEM samples", cem.samples, min=8, step=1)
            self.cem_iters = gui.add_number("CEM iterations", cem.iterations, min=1, step=1)
            self.refine_steps = gui.add_number("Refine steps", MPC_PLUS["refine_steps"], min=0, step=1,
                                               hint="Adam steps polishing CEM's best plans through the model "
                                                    "(not in the paper; 0: the paper's planner)")
            self.action_penalty = gui.add_number("Effort penalty", MPC_PLUS["action_penalty"], min=0.0, step=1e-4,
                                                 hint="cost per squared planned action (normalised units) that "
                                                      "keeps MPC still near the goal (not in the paper; 0: the "
                                                      "paper's pixel cost alone)")
            self.offset_correction = gui.add_checkbox("Offset correction", MPC_PLUS["offset_correction"],
                                                      hint="add the model's static error on the frame now to its "
                                                           "predictions before the cost (not in the paper)")
            self.mpc_button = gui.add_button("Run MPC", icon="target")
            self.mpc_button.on_click(lambda _: self._start(self._mpc_job))
            self.centroid_button = gui.add_button("Centroid baseline", icon="focus-centered")
            self.centroid_button.on_click(lambda _: self._start(self._centroid_job))

        self._plot_at = 0.0  # time.monotonic() of the last live-plot redraw
        self._show_goal(state.active_goal)  # a goal may have been made active while the panel was built
        runner.subscribe(self._on_status)

    # -- launching (GUI callbacks: build the job, post it, return) -----------------------
    def _start(self, make: Callable[[], Any]) -> None:
        try:
            self.runner.submit(make())
        except TactileStudioError as exc:
            self.state.notify("Cannot start", str(exc), "warning")

    def _start_collect(self) -> None:
        self._start(self._collect_job)

    def _collect_job(self):
        spec = self.collect_rig.value
        name = self.collect_name.value.strip() or f"{Path(spec.split(':')[-1]).stem}-{datetime.now():%Y%m%d-%H%M%S}"
        name = check_name("dataset", name)
        hardware = not self.state.is_simulated
        return self._defs.make_collect_job(spec, self.state.datasets_dir / name, int(self.collect_episodes.value),
                                           lend_rig=self.state.lend_rig if hardware else None,
                                           watch=None if hardware else self.state.collection)

    def _datasets(self) -> list[str]:
        """Datasets whose manifest reads (a bad one is listed as skipped in the Review tab)."""
        from tactile_studio.studio.workspace import scan_datasets

        return sorted(p.name for p in scan_datasets(self.state.datasets_dir)[0])

    def _refresh_datasets(self) -> None:
        names = self._datasets() or ["(no datasets)"]
        self.train_data.options = names
        if self.train_data.value not in names:
            self.train_data.value = names[0]

    def _train_job(self):
        dataset = self.train_data.value
        if dataset not in self._datasets():
            raise TactileStudioError("no dataset to train on: collect one first")
        config = self.train_config.value
        name = check_name("model", self.train_name.value.strip() or f"{dataset}-{config}")
        return self._defs.make_train_job(self.state.datasets_dir / dataset, self.state.models_dir / name,
                                         steps=int(self.train_steps.value), config=config,
                                         resume=bool(self.train_resume.value))

    def _show_goal(self, name: str | None) -> None:
        self.goal_md.content = goal_line(name)

    def _refresh_models(self) -> None:
        names = self._defs.model_choices(self.state.models_dir, task=self.state.task)
        self.mpc_model.options = names
        if self.mpc_model.value not in names:
            self.mpc_model.value = self._defs.BUNDLED

    def _goal_path(self):
        if self.state.active_goal is None:
            raise TactileStudioError("no active goal: capture or select one in the Goals tab")
        return self.state.goals_dir / f"{self.state.active_goal}.png"

    def _rig(self):
        rig = self.state.rig
        if rig is None:
            raise TactileStudioError(self.state.why_no_rig())
        return rig

    def _mpc_job(self):
        choice = self.mpc_model.value
        model = None if choice == self._defs.BUNDLED else self.state.models_dir / choice
        return self._defs.make_mpc_job(self._rig(), self._goal_path(), model, steps=int(self.mpc_steps.value),
                                       cem_samples=int(self.cem_samples.value), cem_iters=int(self.cem_iters.value),
                                       refine_steps=int(self.refine_steps.value),
                                       action_penalty=float(self.action_penalty.value),
                                       offset_correction=bool(self.offset_correction.value),
                                       run_dir=self.state.runs_dir / f"mpc-{datetime.now():%Y%m%d-%H%M%S}")

    def _centroid_job(self):
        return self._defs.make_centroid_job(self._rig(), self._goal_path(), steps=int(self.mpc_steps.value),
                                            run_dir=self.state.runs_dir / f"centroid-{datetime.now():%Y%m%d-%H%M%S}")

    # -- showing (runner thread) ---------------------------------------------------------
    def _show_plots(self, status: JobStatus) -> None:
        """The live loss curves (training) or the curve per step (runs), redrawn at most every PLOT_EVERY_S."""
        curves, plot = status.progress.get("curves"), status.progress.get("plot")
        if curves is None and (plot is None or len(plot.get("x", ())) < 2):
            return
        now = time.monotonic()
        if status.running and now - self._plot_at < PLOT_EVERY_S:
            return
        self._plot_at = now
        if curves is not None:
            self.train_plot.image = curves_plot(curves).image
            self.train_plot.visible = True
        else:
            self.plot.image = cost_plot(plot).image
            self.plot.visible = True

    def _on_status(self, status: JobStatus) -> None:
        self.status_md.content = status_line(status)
        fraction = float(status.progress.get("fraction", 0.0) or 0.0)
        self.bar.value = 100.0 * min(1.0, max(0.0, fraction))
        self.bar.animated = status.running
        self.bar.color = {"failed": "red", "cancelled": "yellow", "done": "green"}.get(status.state)
        self.cancel_button.disabled = status.state != "running"
        self.collect_button.disabled = status.running
        for button in (self.train_button, self.mpc_button, self.centroid_button):
            button.disabled = status.running
        strip = status.progress.get("strip")
        if strip is not None:
            self.strip.image = strip
            self.strip.visible = True
            self.strip_md.content = f"{status.name}: {status.progress.get('text', '')}"
        self._show_plots(status)
        if status.running:
            if status.kind == "train":
                self.train_md.content = f"**{status.name}:** {status.state}"
            return
        if status.state == "failed":
            self.state.notify(f"{status.name} failed", status.error or "unknown error", "error")
        elif status.state == "cancelled":
            self.state.notify(f"{status.name} cancelled", status.progress.get("text", "stopped"), "warning")
        elif status.state == "done":
            self.state.notify(f"{status.name} done", status.progress.get("text", ""), "success")
        if status.kind == "collect":
            self.state.emit("datasets", status.result)
        elif status.kind == "train":
            verdict = (status.result or {}).get("verdict")
            self.train_md.content = (f"**{status.name}:** {status.state}"
                                     + (f"; {for_studio(status.error)}" if status.error else "")
                                     + (f"  \n**{verdict}**" if verdict else ""))
            self.state.emit("models", status.result)
        elif status.kind in ("mpc", "centroid", "same-start"):
            self.state.emit("runs", status.result)
