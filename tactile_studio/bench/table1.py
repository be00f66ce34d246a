"""The paper's Table 1 and Figs. 5-6 on the simulated rig: tactile MPC vs the centroid baseline.

The controllers: ``mpc`` (tactile MPC), ``centroid`` (the paper's baseline: a fixed, tuned
step length along the centroid error; the issue's targets compare MPC with this one) and
``centroid_p`` (the proportional centroid controller, a stronger baseline that is *not in
the paper*, reported as an extra row).

Per episode ``i`` of a task (seeds are lists, so every stream is independent)::

    goal   = make_goal(rig, default_rng([seed, i, 0]))     a reset, a press, random moves
    start  = default_rng([seed, i, 1])                      a fresh Generator per controller:
                                                            the same reset, jitter and depth
    for controller in (mpc, centroid, centroid_p):          20 steps, then scored
        run_episode(...)
    CEM    = default_rng([seed, i, 2])

(:mod:`tactile_studio.bench.trials` runs the trials, here or in worker processes.)

Metrics (from the simulator's true indentation maps): L2 (mm) between the pressure
centroids of the final and the goal frame, the final-image MSE at 48x64, and for the die
success = the goal face on top. ``results.json`` keeps the issue's schema (and adds
fields); ``table1.md`` and the ``fig_*.png`` plots sit beside it; every run is recorded
under ``runs/<controller>/ep_XXX`` for the studio's review panel.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from tactile_studio.bench.goals import GoalConfig
from tactile_studio.bench.plots import threshold_plot, write_png
from tactile_studio.bench.trials import Trial, run_trials
from tactile_studio.control import MPC_PLUS
from tactile_studio.control.centroid import CentroidConfig
from tactile_studio.control.episode import RunConfig
from tactile_studio.control.mpc import MPCConfig
from tactile_studio.control.registry import ALL_CONTROLLERS, CONTROLLERS, MPC_CONTROLLERS, PLANNERS
from tactile_studio.control.registry import centroid_config as registry_centroid_config
from tactile_studio.errors import ConfigError
from tactile_studio.fileio import atomic_write_bytes
from tactile_studio.model.checkpoint import bundled_name
from tactile_studio.provenance import describe, environment
from tactile_studio.rig import SIM_TASKS, sim_spec
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL, EFFECTS, level_problem
from tactile_studio.tasks import task_spec

LABELS = {"mpc": "tactile MPC", "mpc_plus": "tactile MPC + refinement, effort penalty, offset correction (not in the paper)",
          "centroid": "centroid baseline (paper: fixed step)",
          "centroid_p": "proportional centroid (not in the paper)",
          "oracle": "oracle: the paper's planner with the simulator as its model (a bound, not in the paper)"}
PLOT_LABELS = {"mpc": "tactile MPC (paper's planner)", "mpc_plus": "tactile MPC+ (not in the paper)",
               "centroid": "centroid baseline (paper)", "centroid_p": "proportional centroid (not in the paper)",
               "oracle": "oracle (the simulator as the model)"}


@dataclass(frozen=True)
class BenchConfig:
    """One task's benchmark."""

    task: str = "ball"
    level: str = DEFAULT_LEVEL  # the simulator level (tactile_studio.rig.sim.bench)
    effects: tuple[str, ...] | None = None  # bench level: only these effects on (the ablation); None: all
    episodes: int = 30  # the paper: 30 trials per task
    seed: int = 0
    controllers: tuple[str, ...] = CONTROLLERS
    run: RunConfig = field(default_factory=RunConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)  # "mpc" runs it with control.MPC_PAPER's fields
    plus: dict = field(default_factory=lambda: dict(MPC_PLUS))  # "mpc_plus": cfg.mpc with these fields
    centroid_step_mm: float | None = None  # centroid: signed step (sign * step_mm); None: the task's tuning (tasks.py)
    centroid_gain_mm_per_px: float | None = None  # centroid_p: gain; None: the task's tuned gain (tasks.py)
    goals: GoalConfig = field(default_factory=GoalConfig)
    save_runs: bool = True

    def __post_init__(self) -> None:
        if self.task not in SIM_TASKS:
            raise ConfigError(f"BenchConfig.task must be one of {', '.join(SIM_TASKS)}, got {self.task!r}")
        if problem := level_problem(self.level):
            raise ConfigError(f"BenchConfig.level: {problem}")
        if self.effects is not None and (self.level != "bench" or set(self.effects) - set(EFFECTS)):
            raise ConfigError(f"BenchConfig.effects: some of {', '.join(EFFECTS)} on the bench level, "
                              f"got {self.effects!r} on {self.level!r}")
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise ConfigError(f"BenchConfig.episodes must be a positive integer, got {self.episodes!r}")
        bad = set(self.controllers) - set(ALL_CONTROLLERS)
        if bad or not self.controllers:
            raise ConfigError(f"BenchConfig.controllers must be some of {ALL_CONTROLLERS}, got {self.controllers!r}")
        if self.centroid_step_mm is not None and not (math.isfinite(self.centroid_step_mm)
                                                      and self.centroid_step_mm != 0):
            raise ConfigError(f"BenchConfig.centroid_step_mm must be a non-zero signed length, "
                              f"got {self.centroid_step_mm!r}")
        if set(self.plus) - set(MPC_PLUS):
            raise ConfigError(f"BenchConfig.plus may set {', '.join(MPC_PLUS)}, got {sorted(self.plus)}")
        replace(self.mpc, **self.plus)  # MPCConfig checks the values


Progress = Callable[[str, int, str, dict], None]  # (task, episode, controller, its entry: l2_mm, mse, success...)


def median_or_none(values: list[float | None]) -> float | None:
    """Median, counting None (no contact at the end) as infinitely far; None if that is the median."""
    if not values:
        return None
    v = np.array([math.inf if x is None else x for x in values], dtype=float)
    m = float(np.median(v))
    return m if math.isfinite(m) else None


def centroid_config(name: str, cfg: BenchConfig) -> CentroidConfig:
    """The config of ``centroid`` (fixed step) or ``centroid_p`` (proportional) for ``cfg``'s task."""
    return registry_centroid_config(name, cfg.task, cfg.level, step_mm=cfg.centroid_step_mm,
                                    gain_mm_per_px=cfg.centroid_gain_mm_per_px)


def run_task(cfg: BenchConfig, predictor, out_dir: Path | None, *, model_name: str = "",
             progress: Progress | None = None, workers: int = 1) -> dict:
    """Run one task's benchmark; write results.json, table1.md and plots to ``out_dir`` (if given).

    ``workers`` processes run the trials in parallel, with the same results
    (:mod:`tactile_studio.bench.trials`).

    Returns:
        The results dictionary (the schema of ``results.json``).
    """
    out = None if out_dir is None else Path(out_dir)

    def heard(trial: Trial) -> None:
        if progress is not None:
            for name, entry in trial.entries.items():
                progress(cfg.task, trial.index, name, entry)

    trials = run_trials(cfg, predictor, out, workers=workers, on_trial=heard)
    per = {c: [t.entries[c] for t in trials] for c in cfg.controllers}
    replan = {c: [s for t in trials for s in t.replan_s[c]] for c in cfg.controllers if c in PLANNERS}
    results = summarise(cfg, per, replan, model_name)
    if out is not None:
        write_outputs(out, [results])
    return results


def _replan_summary(seconds: list[float]) -> dict:
    r = np.asarray(seconds, dtype=float)
    return {"median": float(np.median(r)) if r.size else None,
            "p90": float(np.percentile(r, 90)) if r.size else None, "count": int(r.size)}


def summarise(cfg: BenchConfig, per: dict[str, list[dict]], replan: dict[str, list[float]],
              model_name: str) -> dict:
    """The results dictionary; ``replan_s`` is the paper planner's ("mpc", else "mpc_plus")."""
    controllers = {}
    by_face = task_spec(cfg.task).metric == "face"  # the die: success = the goal face on top
    for name, eps in per.items():
        success = [e["success"] for e in eps]
        controllers[name] = {
            "median_l2_mm": median_or_none([e["l2_mm"] for e in eps]),
            "median_mse": median_or_none([e["mse"] for e in eps]),
            "success_rate": (float(np.mean(success)) if by_face and eps else None),
            "successes": int(sum(bool(s) for s in success)) if by_face else None,
            # the die: runs whose top face changed at any step (a tip, whether or not to the goal)
            "tipped_runs": (int(sum(bool(e.get("tipped")) for e in eps))
                            if by_face and any(e.get("tipped") is not None for e in eps) else None),
            "p90_l2_mm": _percentile([e["l2_mm"] for e in eps], 90),
            "median_deflection_err_deg": median_or_none([e["deflection_err_deg"] for e in eps])
            if any(e["deflection_err_deg"] is not None for e in eps) else None,
            "lift_goals": lift_goal_counts(eps),
            "episodes": eps,
        }
    by_controller = {name: _replan_summary(v) for name, v in replan.items()}
    main = by_controller.get("mpc") or by_controller.get("mpc_plus") or _replan_summary([])
    return {
        "task": cfg.task, "level": cfg.level, "rig": sim_spec(cfg.task, cfg.level),
        "effects": None if cfg.effects is None else list(cfg.effects), "episodes": cfg.episodes,
        "seed": cfg.seed, "model": model_name,
        "controllers": controllers,
        "replan_s": main,
        "replan_s_by_controller": by_controller,
        "date": _dt.date.today().isoformat(),
        "environment": environment(),  # the versions and the CPU these numbers were measured with
        "paper": task_spec(cfg.task).paper,  # Table 1: median L2 mm (ball, stick), success (die)
        "config": {"steps": cfg.run.steps, "mpc": asdict(cfg.mpc), "mpc_plus": dict(cfg.plus),
                   "horizon": cfg.mpc.horizon_for(cfg.task),
                   "centroid": _centroid_summary("centroid", cfg), "centroid_p": _centroid_summary("centroid_p", cfg),
                   "torch_threads": torch.get_num_threads(),
                   "goals": asdict(cfg.goals)},
    }


DEFLECTION_REACHED_DEG = 3.0  # a stick run reached its goal's deflection within this (issue 26)


def lift_goal_counts(eps: list[dict]) -> dict | None:
    """On the goals that took a lift to make: how many, in how many runs the controller lifted
    and pressed again, and (the stick) how many ended within DEFLECTION_REACHED_DEG of the
    goal's deflection. None where no goal took a lift."""
    lifts = [e for e in eps if e.get("goal_lifts")]
    if not lifts:
        return None
    out = {"goals": len(lifts), "lifted_and_pressed": int(sum(bool(e.get("lifted_and_pressed")) for e in lifts))}
    errs = [e.get("deflection_err_deg") for e in lifts]
    if any(v is not None for v in errs):
        out["deflection_reached"] = int(sum(v is not None and v <= DEFLECTION_REACHED_DEG for v in errs))
    return out


def lift_goals_markdown(all_results: list[dict]) -> str | None:
    """A line per task whose goals took lifts: per controller, runs that lifted and pressed again,
    and runs that reached the goal's deflection, out of those goals."""
    lines = []
    for r in all_results:
        parts = []
        for name, c in r["controllers"].items():
            g = c.get("lift_goals")
            if g:
                reached = "" if "deflection_reached" not in g else (
                    f", reached the deflection (within {DEFLECTION_REACHED_DEG:g}°) in {g['deflection_reached']}")
                parts.append(f"{LABELS[name]} lifted and pressed again in {g['lifted_and_pressed']}{reached}")
        if parts:
            goals = next(c["lift_goals"]["goals"] for c in r["controllers"].values() if c.get("lift_goals"))
            lines.append(f"{r['task'].capitalize()}, the {goals} goals that took a lift: " + "; ".join(parts) + ".")
    return "\n".join(lines) if lines else None


def _centroid_summary(name: str, cfg: BenchConfig) -> dict:
    c = centroid_config(name, cfg)
    if c.mode == "fixed":
        return {"mode": "fixed", "sign": c.sign, "step_mm": c.step_mm, "deadband_px": c.deadband_px}
    return {"mode": "proportional", "gain_mm_per_px": c.gain_mm_per_px, "max_step_mm": c.max_step_mm,
            "deadband_px": c.deadband_px}


def _percentile(values: list[float | None], q: float) -> float | None:
    v = np.array([math.inf if x is None else x for x in values], dtype=float)
    if not v.size:
        return None
    with np.errstate(invalid="ignore"):  # runs that never saw the goal are inf: inf - inf on the way
        p = float(np.percentile(v, q))
    return p if math.isfinite(p) else None


def _fmt(value, fmt: str) -> str:
    return "n/a" if value is None else format(value, fmt)


def table_markdown(all_results: list[dict]) -> str:
    """The paper's Table 1 for the tasks in ``all_results`` (median L2 mm; die: success)."""
    tasks = [r["task"] for r in all_results]
    lines = ["| controller | " + " | ".join(task_spec(t).label for t in tasks) + " |",
             "|---|" + "---|" * len(tasks)]
    names = [c for c in ALL_CONTROLLERS if any(c in r["controllers"] for r in all_results)]
    for name in names:
        cells = []
        for r in all_results:
            c = r["controllers"].get(name)
            if c is None:
                cells.append("-")
            elif task_spec(r["task"]).metric == "face":
                tipped = c.get("tipped_runs")
                cells.append(f"{100 * c['success_rate']:.1f} % ({c['successes']}/{len(c['episodes'])})"
                             + ("" if tipped is None else f"; tipped in {tipped}"))
            else:
                deflection = c.get("median_deflection_err_deg")
                cells.append(_fmt(c["median_l2_mm"], ".2f") + ("" if deflection is None else f" ({deflection:.1f}°)"))
        lines.append(f"| {LABELS[name]} | " + " | ".join(cells) + " |")
    notes = []
    if any(c.get("median_deflection_err_deg") is not None for r in all_results for c in r["controllers"].values()):
        notes.append("Stick: in brackets, the median error of the stick's final deflection against the goal's, degrees.")
    if any(c.get("tipped_runs") is not None for r in all_results for c in r["controllers"].values()):
        notes.append("Die: tipped in = the runs in which the die's top face changed at all.")
    if notes:
        lines += ["", " ".join(notes)]
    lifts = lift_goals_markdown(all_results)
    if lifts:
        lines += ["", lifts]
    if "centroid_p" in names:
        lines.append("")
        lines.append("The proportional centroid controller (step = gain x centroid error) is a stronger baseline "
                     "than the paper's (a fixed, tuned step length along the error); it is not in the paper.")
    levels = sorted({r.get("level", "ideal") for r in all_results})
    lines.append("")
    lines.append(f"Simulator level: {', '.join(levels)}. Measured with {describe(all_results[0]['environment'])}."
                 if "environment" in all_results[0] else f"Simulator level: {', '.join(levels)}.")
    lines.append("")
    lines.append("| task | controller | median L2 [mm] | p90 L2 [mm] | median MSE | episodes |")
    lines.append("|---|---|---|---|---|---|")
    for r in all_results:
        for name, c in r["controllers"].items():
            lines.append(f"| {r['task']} | {LABELS[name]} | {_fmt(c['median_l2_mm'], '.2f')} | "
                         f"{_fmt(c['p90_l2_mm'], '.2f')} | {_fmt(c['median_mse'], '.5f')} | {len(c['episodes'])} |")
    rp = [(f"{r['task']} {name}", s) for r in all_results
          for name, s in r.get("replan_s_by_controller", {"mpc": r["replan_s"]}).items() if s["median"] is not None]
    if rp:
        lines.append("")
        lines.append("Replan time: " + "; ".join(f"{t} median {s['median']:.3f} s, p90 {s['p90']:.3f} s"
                                                    for t, s in rp))
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, all_results: list[dict]) -> None:
    """results.json (one task) or one per task folder, table1.md, and the threshold plots."""
    out.mkdir(parents=True, exist_ok=True)
    for r in all_results:
        folder = out if len(all_results) == 1 else out / r["task"]
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(folder / "results.json", lambda f, r=r: f.write(json.dumps(r, indent=2).encode()))
        ctrl = r["controllers"]
        l2 = {PLOT_LABELS[n]: [e["l2_mm"] for e in c["episodes"]] for n, c in ctrl.items()}
        mse = {PLOT_LABELS[n]: [e["mse"] for e in c["episodes"]] for n, c in ctrl.items()}
        write_png(folder / "fig_l2.png", threshold_plot(l2, title=f"{r['task']}: final centroid distance to the goal",
                                                        xlabel="distance threshold [mm]"))
        write_png(folder / "fig_mse.png", threshold_plot(mse, title=f"{r['task']}: final image MSE to the goal",
                                                         xlabel="MSE threshold"))
    text = table_markdown(all_results)
    atomic_write_bytes(out / "table1.md", lambda f: f.write(text.encode()))


def run_bench(tasks: list[str], base: BenchConfig, out_dir: Path, *, load: Callable[[str, str], object] | None,
              model: str | None = None, progress: Progress | None = None, workers: int = 1) -> list[dict]:
    """Run several tasks; ``load(name_or_path, task)`` gives each task's predictor (default: the
    task's bundled model for the level, :func:`~tactile_studio.model.checkpoint.bundled_name`).

    One task writes into ``out_dir``; several write into ``out_dir/<task>/`` each, plus a
    combined ``out_dir/table1.md``.
    """
    out = Path(out_dir)
    results = []
    for task in tasks:
        cfg = replace(base, task=task)
        name = model or bundled_name(task, cfg.level)
        wants_model = any(c in MPC_CONTROLLERS for c in cfg.controllers)
        predictor = load(name, task) if (wants_model and load is not None) else None
        folder = out if len(tasks) == 1 else out / task
        results.append(run_task(cfg, predictor, folder, model_name=name, progress=progress, workers=workers))
    if len(tasks) > 1:
        text = table_markdown(results)
        atomic_write_bytes(out / "table1.md", lambda f: f.write(text.encode()))
    return results
