"""Review: datasets under ``datasets/*/`` (browse an episode as a strip of its 48x64 frames),
runs under ``runs/`` and models under ``models/*/``.

A run (read with :func:`tactile_studio.control.records.read_run`) shows its goal (name and
image) beside its final frame, its metrics in task units (final L2 in mm from the
simulator's truth, die success; or why there is none), its cost per step and its distance
to the goal per step (uPlot), and, step by step, the frames the best plan predicted against
the real frames that followed (MPC), or all its frames (the centroid baseline).

Runs toward the same goal are compared side by side: the runs are grouped by their goal's
image (:func:`tactile_studio.studio.workspace.goal_digest`: the same goal file, whatever it is
called now and whichever front end made the run), and a goal's group shows a table
(controller, L2 mm and image MSE at the start and the end, die success, actions held at the
travel edge, steps; which runs share a start seed, and where the comparison is unfair), the
final frames side by side and the distance to the goal per step of every run in one plot. On
a simulated rig it also runs the chosen controllers toward that goal from one start (a run's
seed, or a fresh one), so that they can be compared fairly.

An episode or a run is also played back step by step ("Time step" slider,
:mod:`~tactile_studio.studio.playback`): the frame at the step (the native frame where the
recording kept them, else the 48x64 frame, and it says which) and force, position and action
plots with a marker at the step.

A model shows the validation film strip and the numbers ``tactile-studio train`` leaves
beside it (``strip.png``, ``eval.json``), and the task it was trained on.

A file that cannot be read never stops the panel: the workspace is scanned defensively
(:mod:`tactile_studio.studio.workspace`), refused files are listed in a visible line under
the recordings, and an item that fails when opened says why in place of its view.

This module is the panel (its widgets and what they show when); the listing and the views
themselves, plain functions returning pictures and markdown, are in
:mod:`~tactile_studio.studio.recordings`.
"""

from __future__ import annotations

import logging
from pathlib import Path

from tactile_studio.data.episodes import episode_indices, episode_path
from tactile_studio.studio import workspace
from tactile_studio.studio.compare import (
    NEW_START,
    RunRow,
    compare_view,
    group_label,
    group_runs,
    run_goal_of,
    run_row,
    start_choices,
)
from tactile_studio.studio.playback import episode_timeline, frame_at, native_note, plots_at, run_timeline, step_text
from tactile_studio.studio.recordings import (
    Entry,
    dataset_summary,
    episode_strip,
    list_entries,
    model_view,
    planned_steps,
    run_plots,
    run_rows,
    run_view,
)
from tactile_studio.studio.state import StudioState
from tactile_studio.studio.strips import tile
from tactile_studio.studio.workspace import Skipped

log = logging.getLogger(__name__)

NOTHING = "(nothing recorded yet)"
NO_GOALS = "(no runs yet)"


class ReviewPanel:
    """The Review tab; refreshes itself when a collection, training or run job ends."""

    def __init__(self, gui, state: StudioState, runner=None):
        self.state, self.runner = state, runner
        self._start_options: dict[str, int | None] = {}  # Compare's "Start" dropdown: text -> seed (None: fresh)
        self._starts_goal: str | None = None  # the goal (fingerprint) whose starts the dropdown offers
        self._entries: list[Entry] = []
        self._run_cache = None  # (path, record): the planned steps of the run on show
        self._records: dict[Path, tuple[float, object]] = {}  # run dir -> (mtime, record), for comparisons
        self._groups: dict[str, list[RunRow]] = {}  # goal fingerprint -> its runs
        self._group_options: dict[str, str] = {}  # the comparison dropdown's text -> fingerprint
        self.skipped: list[Skipped] = []  # found by the last scan, plus what failed when opened
        self._reported: set[Path] = set()  # skipped files already announced
        self.source = gui.add_dropdown("Recording", [NOTHING])
        self.source.on_update(lambda _: self._show())
        refresh = gui.add_button("Refresh", icon="refresh")
        refresh.on_click(lambda _: self.refresh())
        self.episode = gui.add_slider("Episode", min=0, max=1, step=1, initial_value=0, disabled=True)
        self.episode.on_update(lambda _: self._show())
        self.step = gui.add_slider("Step", min=0, max=1, step=1, initial_value=1, disabled=True,
                                   hint="a run's control step: its plan against what really followed")
        self.step.on_update(lambda _: self._show())
        self.info = gui.add_markdown("")
        self.image = gui.add_image(tile(None, label="nothing selected"), format="png")
        self.cost_plot = gui.add_image(tile(None, label="no run"), label="Cost per step", format="png",
                                       visible=False)
        self.distance_plot = gui.add_image(tile(None, label="no run"), label="This run's distance to the goal",
                                           format="png", visible=False)
        self._timeline = None  # the recording the time slider plays back (playback.Timeline)
        self._timeline_key = None  # what it was read from: (dataset, episode) or (run,)
        with gui.add_folder("Play back step by step"):
            self.time = gui.add_slider("Time step", min=0, max=1, step=1, initial_value=0, disabled=True,
                                       hint="the step on show: its frame, and a marker on the force, position "
                                            "and action plots")
            self.time.on_update(lambda _: self._show_time())
            self.time_md = gui.add_markdown("Choose an episode or a run to play it back.")
            self.time_frame = gui.add_image(tile(None, label="nothing selected"), label="Frame at this step",
                                            format="png", visible=False)
            self.time_plots = gui.add_image(tile(None, label="nothing selected"), label="Force, position and action",
                                            format="png", visible=False)
        with gui.add_folder("Compare runs toward one goal"):
            self.compare_goal = gui.add_dropdown("Goal", [NO_GOALS],
                                                 hint="runs toward the same goal image, whatever made them")
            self.compare_goal.on_update(lambda _: self._show_comparison())
            self.compare_md = gui.add_markdown("Run MPC and the centroid baseline toward a goal to compare them here.")
            self.compare_image = gui.add_image(tile(None, label="no runs"), label="Goal and final frames",
                                               format="png", visible=False)
            self.compare_plot = gui.add_image(tile(None, label="no runs"), label="Distance to the goal per step",
                                              format="png", visible=False)
            self.same_start = None
            if state.is_simulated and runner is not None:  # a real rig cannot be put back where a run began
                self._build_same_start(gui)
        self.skipped_md = gui.add_markdown("")
        for topic in ("datasets", "runs", "models"):
            state.on(topic, lambda _: self.refresh())
        self.refresh()

    def refresh(self) -> None:
        skipped: list[Skipped] = []
        self._entries = list_entries(self.state.datasets_dir, self.state.runs_dir, self.state.models_dir,
                                     skipped=skipped)
        self.skipped = skipped
        self._show_skipped()
        labels = [e.option for e in self._entries] or [NOTHING]
        current = self.source.value
        self.source.options = labels
        self.source.value = current if current in labels else labels[0]
        self._refresh_groups()
        self._show()

    def _refresh_groups(self) -> None:
        self._groups = group_runs(run_rows(self.state.runs_dir))
        self._group_options = {group_label(rows): digest for digest, rows in self._groups.items()}
        options = list(self._group_options) or [NO_GOALS]
        current = self.compare_goal.value
        self.compare_goal.options = options
        self.compare_goal.value = current if current in options else options[0]
        self._show_comparison()

    def select_comparison(self, digest: str) -> None:
        """Show the runs toward the goal with fingerprint ``digest`` (a run's own goal, when one is opened)."""
        option = next((o for o, d in self._group_options.items() if d == digest), None)
        if option is not None and option != self.compare_goal.value:
            self.compare_goal.value = option  # its on_update redraws

    def _record(self, path: Path):
        from tactile_studio.control.records import read_run

        stamp = workspace.mtime(path / "run.json")
        cached = self._records.get(path)
        if cached is None or cached[0] != stamp:
            cached = (stamp, read_run(path))
            self._records[path] = cached
        return cached[1]

    def _show_comparison(self) -> None:
        rows = self._groups.get(self._group_options.get(self.compare_goal.value, ""), [])
        self._refresh_starts(rows)
        if not rows:
            self.compare_image.visible = self.compare_plot.visible = False
            self.compare_md.content = "Run MPC and the centroid baseline toward a goal to compare them here."
            return
        try:
            records = [self._record(r.path) for r in rows]
            image, plot, text = compare_view(rows, records)
        except Exception as exc:  # a run that passed the scan but fails to open: say so, keep the panel
            log.warning("cannot compare the runs toward %s: %s", rows[-1].goal_label, exc)
            self.compare_image.visible = self.compare_plot.visible = False
            self.compare_md.content = f"cannot compare the runs toward {rows[-1].goal_label}: {exc}"
            return
        self.compare_md.content = text
        self.compare_image.image, self.compare_plot.image = image, plot
        self.compare_image.visible = self.compare_plot.visible = True

    def _build_same_start(self, gui) -> None:
        """Run the chosen controllers toward the compared goal from one start (the rig's reset seed)."""
        self.same_start = gui.add_dropdown("Start", [NEW_START], hint="on the simulated rig a run's seed is its "
                                           "start: the same seed resets the rig to the same place")
        self.same_centroid = gui.add_checkbox("Centroid baseline", True)
        self.same_mpc = gui.add_checkbox("MPC (bundled model)", True)
        self.same_steps = gui.add_number("Run steps", 20, min=1, step=1)
        self.same_button = gui.add_button("Run them from this start", icon="player-play", disabled=True)
        self.same_button.on_click(lambda _: self._run_from_same_start())

    def _refresh_starts(self, rows: list[RunRow]) -> None:
        if self.same_start is None:
            return
        self._start_options = start_choices(rows) if rows else {}
        options = list(self._start_options) or [NEW_START]
        current, goal = self.same_start.value, rows[-1].goal_digest if rows else None
        self.same_start.options = options
        # another goal: its first run's start; the same goal (a refresh): what was chosen, while it is offered
        keep = goal == self._starts_goal and current in options
        self.same_start.value = current if keep else options[0]
        if rows and goal != self._starts_goal:  # another goal: as many steps as its runs took (the user's otherwise)
            self.same_steps.value = max(r.steps for r in rows) or 20
        self._starts_goal = goal
        self.same_button.disabled = not rows

    def _run_from_same_start(self) -> None:
        """Post the job (the runner runs it); a refusal is a notice, never a traceback."""
        import secrets

        from tactile_studio.errors import TactileStudioError
        from tactile_studio.studio import job_defs

        rows = self._groups.get(self._group_options.get(self.compare_goal.value, ""), [])
        chosen = [name for name, box in (("centroid", self.same_centroid), ("mpc", self.same_mpc)) if box.value]
        try:
            if not rows:
                raise TactileStudioError("no runs toward a goal to compare: run one first")
            if self.state.rig is None:
                raise TactileStudioError(self.state.why_no_rig())
            seed = self._start_options.get(self.same_start.value)
            seed = secrets.randbits(31) if seed is None else seed
            goal = run_goal_of(self._record(rows[-1].path), rows[-1].goal_label)
            self.runner.submit(job_defs.make_same_start_job(self.state.rig, goal, chosen, seed=seed,
                                                            steps=int(self.same_steps.value),
                                                            runs_dir=self.state.runs_dir))
        except TactileStudioError as exc:
            self.state.notify("Cannot start", str(exc), "warning")

    def _show_skipped(self) -> None:
        """The visible line of refused files; each newly refused file is announced once (log + browsers)."""
        root = self.state.workspace
        self.skipped_md.content = workspace.notice(self.skipped, root, what="files in the workspace")
        new = [s for s in self.skipped if s.path not in self._reported]
        if new:
            self._reported |= {s.path for s in new}
            self.state.notify("Skipped unreadable files", "; ".join(s.describe(root) for s in new), "warning")

    def _opened_badly(self, entry: Entry, path: Path, exc: Exception) -> None:
        """An item that passed the scan but failed when opened: say why in its place, and list it."""
        reason = workspace.reason_for(exc, path)
        self.info.content = f"cannot show {entry.label}: {reason}"
        self.image.image = tile(None, label="unreadable")
        if all(s.path != Path(path) for s in self.skipped):
            self.skipped.append(Skipped(Path(path), reason))
            self._show_skipped()

    def _entry(self) -> Entry | None:
        return next((e for e in self._entries if e.option == self.source.value), None)

    def _show(self) -> None:
        entry = self._entry()
        opening = None if entry is None else entry.path  # the file to name if it fails
        try:
            self.step.disabled = True
            self.step.visible = entry is not None and entry.kind == "run"
            self.cost_plot.visible = self.distance_plot.visible = False
            self.episode.visible = entry is None or entry.kind == "dataset"
            if entry is None or entry.kind == "model":
                self._play(None, None)
            if entry is None:
                self.info.content = "Collect a dataset in the Jobs tab, or run MPC, to see it here."
                self.episode.disabled = True
                return
            if entry.kind == "model":
                self.episode.disabled = True
                self.image.image, self.info.content = model_view(entry.path)
                self.info.content += f"\n- trained on the task: {workspace.model_task(entry.path) or 'not recorded'}"
                return
            if entry.kind == "run":
                self.episode.disabled = True
                self._show_run(entry.path)
                return
            indices = episode_indices(entry.path)
            if not indices:
                self._play(None, None)
                self.episode.disabled = True
                self.info.content = dataset_summary(entry.path) + "\n\nno complete episodes yet"
                return
            self.episode.max = max(1, indices[-1])
            self.episode.disabled = len(indices) < 2
            index = int(self.episode.value)
            if index not in indices:
                index = min(indices, key=lambda i: abs(i - index))
            opening = episode_path(entry.path, index)
            strip, caption = episode_strip(entry.path, index)
            self.image.image = strip
            self.info.content = dataset_summary(entry.path) + f"\n\n{caption}"
            stamp = workspace.mtime(opening)
            self._play((entry.path, index, stamp), lambda: episode_timeline(entry.path, index))
        except Exception as exc:  # whatever a bad file provokes: shown in place, never a traceback
            if entry is None:
                raise
            log.warning("cannot show %s: %s", entry.label, exc)
            self._opened_badly(entry, opening, exc)

    def _show_run(self, root: Path) -> None:
        if self._run_cache is None or self._run_cache[0] != root:
            self._run_cache = (root, self._record(root))
            self._plot_run(self._run_cache[1])
            self.select_comparison(run_row(root, self.state.runs_dir).goal_digest)
        self.cost_plot.visible = self.distance_plot.visible = True
        planned = planned_steps(self._run_cache[1])
        step = int(self.step.value)
        if planned:
            self.step.min, self.step.max = planned[0], max(planned[-1], planned[0] + 1)
            if step not in planned:
                step = min(planned, key=lambda k: abs(k - step))
            self.step.disabled = len(planned) < 2
        self.image.image, self.info.content = run_view(root, step, self._run_cache[1])
        record = self._run_cache[1]
        name = root.relative_to(self.state.runs_dir).as_posix() if root.is_relative_to(self.state.runs_dir) else root.name
        self._play((root, id(record)), lambda: run_timeline(record, name))

    def _play(self, key, make) -> None:
        """Play back the recording ``key`` (read with ``make`` when it is new; None: nothing to play)."""
        if key != self._timeline_key:
            self._timeline_key, self._timeline = key, None if make is None else make()
            if self._timeline is not None:
                last = self._timeline.last_step
                self.time.max = max(1, last)
                self.time.value = min(int(self.time.value), last)
                self.time.disabled = last < 1
        self._show_time()

    def _show_time(self) -> None:
        """The step the time slider is at: its frame (native where recorded), numbers and marked plots."""
        timeline = self._timeline
        self.time_frame.visible = self.time_plots.visible = timeline is not None
        if timeline is None:
            self.time.disabled = True
            self.time_md.content = "Choose an episode or a run to play it back."
            return
        try:
            step = timeline.clip(int(self.time.value))
            self.time_md.content = step_text(timeline, step) + "\n\n" + native_note(timeline)
            self.time_frame.image = frame_at(timeline, step)
            self.time_plots.image = plots_at(timeline, step)
        except Exception as exc:  # a recording of unexpected shapes: said in place, never a traceback
            log.warning("cannot play back %s: %s", timeline.name, exc)
            self.time_frame.visible = self.time_plots.visible = False
            self.time_md.content = f"cannot play back {timeline.name}: {exc}"

    def _plot_run(self, record) -> None:
        self.cost_plot.image, self.distance_plot.image = run_plots(record)
