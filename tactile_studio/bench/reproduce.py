"""The paper's whole experiment as one resumable pipeline: collect, train and benchmark each task.

:func:`run_reproduce` (behind ``tactile-studio reproduce``) never prints: it reports
:class:`StageEvent`s to a callback, and the command draws them.

Order: **per task** (collect, train, bench ball; then stick; then die; then the report: 10 stages).
On a 2-core machine nothing would overlap anyway (collection takes ``workers`` processes, training
one), so the total wall time is the same in either order; per task, the first task's Table 1 column
exists after about a third of it, and a task that fails leaves the tasks before it complete.

Resume: ``OUT/reproduce.json`` holds the plan (what decides the results, not ``workers`` or ``threads``)
and a record per stage (``running`` with its wall time so far, ``stopped`` after Ctrl-C, ``done`` with
``wall_s`` over all attempts and ``finished``), rewritten atomically. A later run on the same ``--out``
refuses another plan, skips the done stages and resumes the unfinished one: collection and training
through their own resume (finished episodes and the last checkpoint are kept); a bench killed half-way
is redone from scratch (its episodes are seeded). A stage is done only once its outputs are complete.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tactile_studio.bench import table1
from tactile_studio.bench.trials import threads_per_worker
from tactile_studio.control.episode import RunConfig
from tactile_studio.control.registry import ALL_CONTROLLERS, CONTROLLERS, load_model, planning_threads
from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.fileio import atomic_write_bytes, read_json_object
from tactile_studio.provenance import describe, environment
from tactile_studio.rig import sim_spec
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL, level_problem
from tactile_studio.tasks import task_spec

# The paper's dataset sizes: Tian et al., "Manipulation by Feel", ICRA 2019, collected 7400 ball,
# 3000 analog stick and 4500 die episodes of random exploration (the README's "Bundled models").
PAPER_EPISODES: dict[str, int] = {"ball": 7400, "stick": 3000, "die": 4500}
TASKS: tuple[str, ...] = tuple(PAPER_EPISODES)
TRAIN_CONFIGS = ("fast", "sharp", "tiny")  # --train-config overrides the tasks' recipes (tiny: for tests)
MIN_TRAIN_STEPS = 20  # a scaled-down run still validates, checkpoints and evaluates its model
BENCH_EPISODES = 30  # the paper: 30 trials per task
STATE_FILE = "reproduce.json"
STATE_FORMAT = 1  # reproduce.json's layout; another is refused on resume
SAVE_EVERY_S = 5.0  # how often a running stage's wall time so far is written to the state file
STAGE_NAMES = ("collect", "train", "bench")  # per task; then the report
OPTIONS = {"tasks": "--task", "level": "--level", "fraction": "--fraction", "train_config": "--train-config",  # the plan by option
           "bench_episodes": "--bench-episodes", "bench_steps": "--bench-steps", "controllers": "--controllers",
           "seed": "--seed"}


def _check_int(value, option: str, low: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(f"{option} must be an integer >= {low}, got {value!r}")


@dataclass(frozen=True)
class Plan:
    """What decides the results; stored in ``reproduce.json`` and checked on every resume."""

    tasks: tuple[str, ...] = TASKS
    level: str = DEFAULT_LEVEL
    fraction: float = 1.0  # scales the episode counts and the training steps
    train_config: str | None = None  # None: each task's recipe (tasks.py: the bundled models')
    bench_episodes: int = BENCH_EPISODES
    bench_steps: int = RunConfig().steps  # control steps per bench episode (the authors' 20)
    controllers: tuple[str, ...] = CONTROLLERS
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.tasks or len(set(self.tasks)) != len(self.tasks) or set(self.tasks) - set(TASKS):
            raise ConfigError(f"--task must name some of {', '.join(TASKS)} (or all), each once; got {list(self.tasks)}")
        if problem := level_problem(self.level):
            raise ConfigError(f"--level: {problem}")
        f = self.fraction
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not math.isfinite(f) or not 0 < f <= 1:
            raise ConfigError(f"--fraction must be a number in (0, 1] (1: the paper's scale, 0.1: a quick "
                              f"end-to-end check), got {f!r}")
        if self.train_config is not None and self.train_config not in TRAIN_CONFIGS:
            raise ConfigError(f"--train-config must be one of {', '.join(TRAIN_CONFIGS)}, got {self.train_config!r}")
        _check_int(self.bench_episodes, "--bench-episodes")
        _check_int(self.bench_steps, "--bench-steps")
        if (not self.controllers or len(set(self.controllers)) != len(self.controllers)
                or set(self.controllers) - set(ALL_CONTROLLERS)):
            raise ConfigError(f"--controllers must be a comma-separated list of distinct names from "
                              f"{', '.join(ALL_CONTROLLERS)}; got {','.join(self.controllers) or 'nothing'!r}")
        _check_int(self.seed, "--seed", 0)

    def episodes(self, task: str) -> int:
        """Episodes to collect for ``task``: the paper's count scaled by ``fraction`` (at least 1)."""
        return max(1, round(PAPER_EPISODES[task] * self.fraction))

    def training(self, task: str) -> dict:
        """``task``'s training: its recipe (the bundled model's, tasks.py), the config overridden by
        ``train_config``, the steps scaled by ``fraction``."""
        recipe = task_spec(task).recipe
        steps = max(MIN_TRAIN_STEPS, round(recipe.steps * self.fraction))
        return {"config": self.train_config or recipe.config, "steps": steps,
                "lr_decay_steps": min(steps, round(recipe.lr_decay_steps * self.fraction))}

    def to_json(self) -> dict:
        """The plan with its derived numbers, as stored (plain JSON: lists, not tuples)."""
        return json.loads(json.dumps({**asdict(self), "collect_episodes": {t: self.episodes(t) for t in self.tasks},
                                      "training": {t: self.training(t) for t in self.tasks}}))

    def stages(self) -> list[tuple[str, str | None]]:
        """(stage, task) in the order they run: per task collect, train, bench; then the report."""
        return [(s, t) for t in self.tasks for s in STAGE_NAMES] + [("report", None)]


@dataclass(frozen=True)
class Settings:
    """How fast, not what: free to change between a run and its resume."""

    workers: int = 1  # processes that collect episodes, and that run bench episodes in parallel
    threads: int | None = None  # torch threads for training and planning; None: control.mpc.default_threads()
    # (and in the bench, bench.trials.threads_per_worker)
    command: str = ""  # the command line, for the report

    def __post_init__(self) -> None:
        for option, value in (("--workers", self.workers), ("--threads", 1 if self.threads is None else self.threads)):
            _check_int(value, option)


def stage_key(stage: str, task: str | None) -> str:
    """``collect ball``, ..., ``report``: a stage's name in messages and in ``reproduce.json``."""
    return stage if task is None else f"{stage} {task}"


@dataclass(frozen=True)
class StageEvent:
    """A stage ``start``s, makes ``progress``, is ``done``, ``skipped`` (done earlier) or ``stopped`` (Ctrl-C)."""

    kind: str
    index: int  # 1-based position in the plan's stages
    count: int  # stages in the plan
    stage: str  # collect | train | bench | report
    task: str | None
    done: int = 0
    total: int = 0
    unit: str = ""  # ep | step | run | file
    wall_s: float | None = None  # done, skipped, stopped: the stage's wall time over all its attempts
    metrics: dict = field(default_factory=dict)  # progress: loss, episodes_per_s, l2_mm...; done: the outcome

    @property
    def name(self) -> str:
        return stage_key(self.stage, self.task)


class _Stopped(Exception):
    """The cancel event was seen; the stage stops and stays resumable."""


def _read(path: Path, fix: str) -> dict:
    """A JSON object file; a RecordingError naming it, what is wrong and ``fix``."""
    try:
        return read_json_object(path)
    except RecordingError as exc:
        raise RecordingError(f"{path}: {exc}; {fix}") from None


def _now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def plan_differences(stored: dict, wanted: dict) -> list[str]:
    """The plan fields that differ, in words: the options; if they agree, derived numbers (a new default)."""
    def show(v) -> str:
        return ",".join(map(str, v)) if isinstance(v, list) else json.dumps(v)

    def diff(keys) -> list[str]:
        return [f"its {OPTIONS.get(k, k)} is {show(stored.get(k))} but this run asks for {show(wanted.get(k))}"
                for k in keys if stored.get(k) != wanted.get(k)]
    return diff(OPTIONS) or diff(sorted((set(stored) | set(wanted)) - set(OPTIONS)))


def open_state(out: Path, plan: Plan, settings: Settings) -> dict:
    """A new state for ``out``, or the stored one if its plan is this plan (this run added to its runs);
    a ConfigError if the stored plan differs (each field named) or ``out`` holds files but no state."""
    path, wanted = out / STATE_FILE, plan.to_json()
    if path.exists():
        state = _read(path, "move it away, or start over in a new --out")
        if not isinstance(state.get("plan"), dict) or not isinstance(state.get("stages"), dict):
            raise RecordingError(f"{path} holds no plan and stages: it was not written by tactile-studio reproduce")
        _check_state(path, state)
        differences = plan_differences(state["plan"], wanted)
        if differences:
            raise ConfigError(f"{out} was started with another plan: {'; '.join(differences)}. Re-run with the "
                              "same options to resume it, or choose a new --out")
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"--out {out} already holds files but no {STATE_FILE}, so it is not a reproduce folder; "
                          "choose a new or empty --out")
    else:
        state = {"format": STATE_FORMAT, "created": _now(), "plan": wanted, "stages": {}, "runs": []}
    state.setdefault("runs", []).append({"started": _now(), "command": settings.command,
                                         "workers": settings.workers, "threads": settings.threads})
    return state


def _check_state(path: Path, state: dict) -> None:
    """Refuse a stored state this version cannot resume: another format, or fields of the wrong type."""
    fix = "move it away and start over in a new --out"
    if state.get("format") != STATE_FORMAT:
        raise RecordingError(f"{path}: format {state.get('format')!r}, this version reads format {STATE_FORMAT}; {fix}")
    if not isinstance(state.get("runs", []), list):
        raise RecordingError(f"{path}: 'runs' must be a list of runs, got {state['runs']!r}; {fix}")
    for key, record in state["stages"].items():
        if not isinstance(record, dict):
            raise RecordingError(f"{path}: stage {key!r} must be an object, got {record!r}; {fix}")
        for field_name, kinds in (("wall_s", (int, float)), ("attempts", (int,))):
            value = record.get(field_name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, kinds)
                                      or not math.isfinite(value) or value < 0):
                raise RecordingError(f"{path}: stage {key!r}: {field_name} must be a number >= 0, got {value!r}; "
                                     f"delete that stage's record to redo it, or {fix}")


def save_state(out: Path, state: dict) -> None:
    atomic_write_bytes(out / STATE_FILE, lambda f: f.write(json.dumps(state, indent=2).encode()))


class _Pipeline:
    """One run of the plan over ``out``: the stages in order, each skipped, resumed or run."""

    def __init__(self, out: Path, plan: Plan, settings: Settings, state: dict,
                 on_event: Callable[[StageEvent], None], cancel: threading.Event):
        self.out, self.plan, self.settings, self.state = out, plan, settings, state
        self.on_event, self.cancel, self.stages = on_event, cancel, plan.stages()

    def run(self) -> bool:
        """True if it stopped on the cancel event (the unfinished stage resumes), False when all is done."""
        save_state(self.out, self.state)
        work = {"collect": self._collect, "train": self._train, "bench": self._bench, "report": self._report}
        try:
            for index, (stage, task) in enumerate(self.stages, 1):
                self._stage(index, stage, task, work[stage])
        except _Stopped:
            return True
        return False

    def _event(self, kind: str, index: int, stage: str, task: str | None, **kw) -> None:
        self.on_event(StageEvent(kind, index, len(self.stages), stage, task, **kw))

    def _stage(self, index: int, stage: str, task: str | None, work) -> None:
        key = stage_key(stage, task)
        record = self.state["stages"].get(key) or {}
        if record.get("status") == "done":
            return self._event("skipped", index, stage, task, wall_s=record.get("wall_s"))
        self._stop_if_cancelled()
        spent, attempts = float(record.get("wall_s") or 0.0), int(record.get("attempts") or 0) + 1
        started, t0 = record.get("started") or _now(), time.monotonic()
        saved, (total, unit) = t0, self._size(stage, task)

        def mark(status: str, **extra) -> float:
            wall = round(spent + time.monotonic() - t0, 3)
            self.state["stages"][key] = {"status": status, "wall_s": wall, "attempts": attempts, "started": started,
                                         **extra}
            save_state(self.out, self.state)
            return wall

        def tick(done: int, **metrics) -> None:
            nonlocal saved
            self._event("progress", index, stage, task, done=done, total=total, unit=unit, metrics=metrics)
            if time.monotonic() - saved > SAVE_EVERY_S:
                saved = time.monotonic()
                mark("running")

        mark("running")
        self._event("start", index, stage, task, total=total, unit=unit)
        try:
            outcome = work(task, tick)
        except BaseException as exc:
            # Ctrl-C: a terminal's SIGINT also reaches the worker processes, which then fail in their own ways
            if not (isinstance(exc, (_Stopped, KeyboardInterrupt)) or self.cancel.is_set()):
                raise
            self._event("stopped", index, stage, task, wall_s=mark("stopped"))
            raise _Stopped from None
        self._event("done", index, stage, task, wall_s=mark("done", finished=_now(), outcome=outcome), metrics=outcome)

    def _size(self, stage: str, task: str | None) -> tuple[int, str]:
        """The stage's units of work: episodes, optimizer steps, controller runs, files."""
        if stage == "collect":
            return self.plan.episodes(task), "ep"
        if stage == "train":
            return self.plan.training(task)["steps"], "step"
        if stage == "bench":
            return self.plan.bench_episodes * len(self.plan.controllers), "run"
        return 1, "file"

    def _stop_if_cancelled(self) -> None:
        if self.cancel.is_set():
            raise _Stopped

    def _collect(self, task: str, tick) -> dict:
        from tactile_studio.data.collect import CollectConfig, collect

        total, root = self.plan.episodes(task), self.out / task / "data"
        cfg = CollectConfig(episodes=total, seed=self.plan.seed).for_task(task)
        final = collect(sim_spec(task, self.plan.level), root, cfg, workers=self.settings.workers,
                        resume=root.is_dir() and any(root.iterdir()), cancel=self.cancel,
                        progress=lambda p: tick(p.done, episodes_per_s=p.episodes_per_s))
        self._stop_if_cancelled()
        if final.done < total:
            raise RecordingError(f"collect {task}: {final.done} of {total} episodes after the run; re-run to resume")
        return {"episodes": final.done, "written_now": final.written_now, "episodes_per_s": final.episodes_per_s}

    def _train(self, task: str, tick) -> dict:
        from tactile_studio.model.evaluate import write_report as write_eval
        from tactile_studio.model.train import TrainConfig, train

        cfg = TrainConfig(**self.plan.training(task), seed=self.plan.seed)
        data, model_dir = self.out / task / "data", self.out / task / "model"
        resume = (model_dir / "model.pt").is_file()  # a killed run's last checkpoint
        final = train(data, model_dir, cfg, resume=resume, cancel=self.cancel,
                      progress=lambda p: tick(p.step, loss=p.loss, val_loss=p.val_loss))
        self._stop_if_cancelled()
        if final.step < cfg.steps:
            raise RecordingError(f"train {task}: stopped at step {final.step} of {cfg.steps}; re-run to resume")
        ratio = write_eval(model_dir, data, final)["ratio_last_step"]
        _, train_loss, val_loss = final.history[-1] if final.history else (None, None, None)
        return {"steps": final.step, "resumed": resume, "train_loss": train_loss, "val_loss": val_loss,
                "ratio_last_step": ratio}

    def _bench(self, task: str, tick) -> dict:
        folder = self.out / task / "bench"
        if folder.exists():  # a bench killed half-way: redone from scratch (run_bench wants an empty folder)
            shutil.rmtree(folder)
        cfg = table1.BenchConfig(task=task, level=self.plan.level, episodes=self.plan.bench_episodes,
                                 seed=self.plan.seed, controllers=self.plan.controllers,
                                 run=RunConfig(steps=self.plan.bench_steps))
        runs = 0

        def on_run(_task: str, episode: int, controller: str, entry: dict) -> None:
            nonlocal runs
            runs += 1
            tick(runs, controller=controller, episode=episode, l2_mm=entry.get("l2_mm"), success=entry.get("success"))
            self._stop_if_cancelled()  # run_bench takes no cancel event: stop after the run that just ended

        with planning_threads(self.settings.threads or threads_per_worker(self.settings.workers)):
            results = table1.run_bench([task], cfg, folder, load=load_model,
                                       model=str(self.out / task / "model" / "model.pt"), progress=on_run,
                                       workers=self.settings.workers)
        return {name: {"median_l2_mm": c["median_l2_mm"], "success_rate": c["success_rate"]}
                for name, c in results[0]["controllers"].items()}

    def _report(self, _task: None, tick) -> dict:
        write_report(self.out, self.plan, self.state)
        tick(1)
        return {"report": "report.md"}


def _secs(s: float | None) -> str:
    return "-" if s is None else (f"{s:.1f} s" if s < 100 else f"{s:.0f} s ({s / 60:.1f} min)")


def write_report(out: Path, plan: Plan, state: dict) -> None:
    """``out/report.md`` and ``out/report.json``: Table 1 over the tasks' ``results.json``, the figures,
    the models' held-out error, the wall time per stage and task, the versions and the commands."""
    redo = f"its stage is marked done: delete that stage's record in {STATE_FILE} to redo it"
    results = [_read(out / t / "bench" / "results.json", redo) for t in plan.tasks]
    evals = {t: _read(out / t / "model" / "eval.json", redo) for t in plan.tasks}
    walls = {t: {s: (state["stages"].get(stage_key(s, t)) or {}).get("wall_s") for s in STAGE_NAMES} for t in plan.tasks}
    for w in walls.values():
        w["total"] = sum(v or 0.0 for v in w.values())
    walls["all"] = {s: sum(w[s] or 0.0 for w in walls.values()) for s in (*STAGE_NAMES, "total")}
    keys = ("median_l2_mm", "p90_l2_mm", "median_mse", "success_rate", "successes")
    p = state["plan"]
    report = {"plan": p, **environment(), "runs": state.get("runs", []), "wall_s": walls,
              "table1": {r["task"]: {n: {k: c.get(k) for k in keys} for n, c in r["controllers"].items()} for r in results},
              "paper": {r["task"]: r["paper"] for r in results},
              "models": {t: {k: e.get(k) for k in ("steps", "val_loss", "ratio_last_step")} for t, e in evals.items()}}
    def paper_value(task: str, v) -> str:
        return "-" if v is None else (f"{100 * v:.1f} %" if task_spec(task).metric == "face" else f"{v:.2f} mm")

    paper = "; ".join(f"{t}: MPC {paper_value(t, v.get('mpc'))}, centroid {paper_value(t, v.get('centroid'))}"
                      for t, v in report["paper"].items())
    md = [f"# Manipulation by Feel, reproduced on the simulated rig ({plan.level} level)", "",
          f"Plan: {plan.fraction:g} of the paper's scale: episodes "
          + ", ".join(f"{t} {n}" for t, n in p["collect_episodes"].items())
          + "; training " + ", ".join(f"{t} `{r['config']}` {r['steps']} steps (the last {r['lr_decay_steps']} annealed)"
                                     for t, r in p["training"].items()) + "; "
          f"bench {plan.bench_episodes} episode{'s' if plan.bench_episodes != 1 else ''} x {p['bench_steps']} steps per task ({', '.join(plan.controllers)}); "
          f"seed {plan.seed}.", "", "## Table 1", "", table1.table_markdown(results),
          f"The paper (real bench): {paper}.", "", "## Figures and models", "",
          "| task | episodes | figures | held-out MSE / copy-last (last step) |", "|---|---|---|---|"]
    md += [f"| {t} | {p['collect_episodes'][t]} | [fig_l2]({t}/bench/fig_l2.png), [fig_mse]({t}/bench/fig_mse.png), "
           f"[strip]({t}/model/strip.png) | {evals[t]['ratio_last_step']:.2f} |" for t in plan.tasks]
    md += ["", "## Wall time", "", "| task | collect | train | bench | total |", "|---|---|---|---|---|"]
    md += [f"| {t} | " + " | ".join(_secs(w[s]) for s in (*STAGE_NAMES, "total")) + " |" for t, w in walls.items()]
    md += ["", f"A stage resumed after a kill counts every attempt (a killed one up to {SAVE_EVERY_S:g} s short).",
           "", "## Versions and commands", "", describe(report), ""]
    md += [f"- `{r['command']}` (started {r['started']}, workers {r['workers']}, torch threads "
           f"{r['threads'] or 'default'})" for r in report["runs"]]
    text, blob = "\n".join(md) + "\n", json.dumps(report, indent=2).encode()
    atomic_write_bytes(out / "report.json", lambda f: f.write(blob))
    atomic_write_bytes(out / "report.md", lambda f: f.write(text.encode()))


def run_reproduce(out: Path, plan: Plan, settings: Settings, *, on_event: Callable[[StageEvent], None] | None = None,
                  cancel: threading.Event | None = None) -> bool:
    """Collect, train and benchmark ``plan.tasks`` into ``out`` (``<task>/{data,model,bench}``,
    ``reproduce.json``, ``report.md``, ``report.json``), resuming whatever an earlier run finished.

    ``on_event`` gets every :class:`StageEvent`; ``cancel`` stops at the next safe point (collect: the
    episodes in flight are dropped; train: a checkpoint is written; bench: after the run in progress).
    Returns True if it stopped so (the same call resumes it), False once ``report.md`` is written; raises
    ConfigError for a plan other than the stored one, or a non-empty ``out`` that is not a reproduce run.
    """
    out = Path(out)
    state = open_state(out, plan, settings)  # the plan and settings were checked when they were made
    out.mkdir(parents=True, exist_ok=True)
    with planning_threads(settings.threads):
        return _Pipeline(out, plan, settings, state, on_event or (lambda e: None), cancel or threading.Event()).run()
