"""``tactile-studio reproduce``: the paper's whole experiment (collect, train, bench, report) in one
resumable command; the pipeline is :mod:`tactile_studio.bench.reproduce`, this module parses and draws."""

from __future__ import annotations

import argparse
import shlex
import sys
import threading
from pathlib import Path

from tactile_studio.commands.sigint import on_ctrl_c
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL, LEVELS

TASK_CHOICES = ("ball", "stick", "die", "all")  # the paper's three (bench/reproduce.py: PAPER_EPISODES)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce",
        help="the paper's whole experiment from nothing: collect, train and bench each task, then a report",
        description="Per task: collect the paper's number of random-exploration episodes, train the predictor "
        "with the task's bundled model's recipe (tasks.py: ball sharp 2500 steps, stick fast 4000, die fast 2500), "
        "run the Table 1 benchmark; then write "
        "OUT/report.md and OUT/report.json (Table 1, figures, wall time per stage, versions). Killed or stopped "
        "(Ctrl-C), the same command resumes it: finished stages are skipped, the unfinished one continues.",
    )
    p.add_argument("--task", choices=TASK_CHOICES, default="all", help="one task, or all three (default)")
    p.add_argument("--out", type=Path, required=True, help="output folder (new, empty, or an earlier run's to resume)")
    p.add_argument("--level", choices=LEVELS, default=DEFAULT_LEVEL,
                   help=f"the simulator level (default {DEFAULT_LEVEL}; ideal: the first, easier rig)")
    p.add_argument("--fraction", type=float, default=1.0,
                   help="scale the episode counts and the training steps (0 < F <= 1; default 1, the paper's; "
                   "0.1 for a quick end-to-end check)")
    p.add_argument("--train-config", default=None,
                   help="the predictor config for every task: fast, sharp or tiny (default: each task's bundled "
                        "model's: ball sharp, stick and die fast; tiny: for tests)")
    p.add_argument("--bench-episodes", type=int, default=None, help="bench trials per task (default 30, as the paper)")
    p.add_argument("--bench-steps", type=int, default=None, help="control steps per bench trial (default 20)")
    p.add_argument("--controllers", default=None,
                   help="comma-separated controllers to bench (default mpc,mpc_plus,centroid,centroid_p)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes collecting episodes and running bench trials (default: one per core, as bench)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads for training and planning (default: 1 on <= 2 cores, else half the cores; "
                        "in the bench, the same for each worker's share of the cores)")
    p.add_argument("--seed", type=int, default=0, help="seeds collection, training and the bench (default 0)")
    p.set_defaults(func=run)


def _plan(args: argparse.Namespace):
    from tactile_studio.bench.reproduce import BENCH_EPISODES, TASKS, Plan
    from tactile_studio.control.registry import CONTROLLERS

    tasks = TASKS if args.task == "all" else (args.task,)
    controllers = CONTROLLERS if args.controllers is None else tuple(
        c.strip() for c in args.controllers.split(",") if c.strip())
    return Plan(tasks=tasks, level=args.level, fraction=args.fraction, train_config=args.train_config,
                bench_episodes=BENCH_EPISODES if args.bench_episodes is None else args.bench_episodes,
                **({} if args.bench_steps is None else {"bench_steps": args.bench_steps}),
                controllers=controllers, seed=args.seed)


def _command_line(args: argparse.Namespace, plan, workers: int, threads: int | None) -> str:
    """As typed (when this process was started as the command), else with every option explicit."""
    typed = sys.argv[1:]
    if typed[:1] == ["reproduce"]:
        return shlex.join(["tactile-studio", *typed])
    return shlex.join(["tactile-studio", "reproduce", "--task", args.task, "--out", str(args.out),
                       "--level", plan.level, "--fraction", f"{plan.fraction:g}", *(["--train-config", plan.train_config] if plan.train_config else []),
                       "--bench-episodes", str(plan.bench_episodes), "--bench-steps", str(plan.bench_steps), "--controllers", ",".join(plan.controllers),
                       "--workers", str(workers), *(["--threads", str(threads)] if threads else []), "--seed", str(plan.seed)])


def _seconds(s: float | None) -> str:
    return "?" if s is None else (f"{s:.1f} s" if s < 100 else f"{s:.0f} s ({s / 60:.1f} min)")


def _postfix(event) -> str:
    """The bar's postfix: ep/s while collecting, the loss while training, the last run's result in the bench."""
    m = event.metrics
    if event.stage == "collect":
        return f"{m.get('episodes_per_s', 0.0):.2f} ep/s"
    if event.stage == "train":
        val = m.get("val_loss")
        return f"loss {m.get('loss', float('nan')):.5f}" + ("" if val is None else f", val {val:.5f}")
    if event.stage == "bench":
        l2 = m.get("l2_mm")
        text = f"ep {m.get('episode')} {m.get('controller')}: L2 {'n/a' if l2 is None else f'{l2:.2f} mm'}"
        return text + ("" if m.get("success") is None else f", {'success' if m['success'] else 'miss'}")
    return ""


def _summary(event) -> str:
    """What a finished stage says after its wall time."""
    m = event.metrics
    if event.stage == "collect":
        return f"{m['episodes']} episodes ({m['written_now']} now)"
    if event.stage == "train":
        return f"{m['steps']} steps, held-out MSE / copy-last {m['ratio_last_step']:.2f}"
    if event.stage == "bench":
        return "; ".join(f"{name} L2 {'n/a' if c['median_l2_mm'] is None else format(c['median_l2_mm'], '.2f')} mm"
                         + ("" if c["success_rate"] is None else f", success {100 * c['success_rate']:.0f} %")
                         for name, c in m.items())
    return m.get("report", "")


class _Display:
    """One tqdm bar for the stage in progress, and one line per finished (or skipped) stage."""

    def __init__(self) -> None:
        self.bar = None

    def __call__(self, event) -> None:
        head = f"[{event.index}/{event.count}] {event.name}"
        if event.kind == "start":
            self.close()
            from tqdm import tqdm

            self.bar = tqdm(total=event.total, unit=event.unit, desc=head, dynamic_ncols=True, file=sys.stdout)
        elif event.kind == "progress" and self.bar is not None:
            self.bar.set_postfix_str(_postfix(event), refresh=False)  # drawn by the update
            self.bar.update(event.done - self.bar.n)
        elif event.kind == "skipped":
            self.write(f"{head}: done earlier ({_seconds(event.wall_s)}), skipped")
        elif event.kind == "done":
            self.close()
            self.write(f"{head}: done in {_seconds(event.wall_s)}: {_summary(event)}")
        elif event.kind == "stopped":
            self.close()
            self.write(f"{head}: stopped after {_seconds(event.wall_s)}")

    def write(self, line: str) -> None:
        if self.bar is not None:
            self.bar.write(line, file=sys.stdout)
        else:
            print(line, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def run(args: argparse.Namespace) -> int:
    from tactile_studio.bench.reproduce import Settings, run_reproduce
    from tactile_studio.bench.trials import default_workers

    plan = _plan(args)
    workers = default_workers() if args.workers is None else args.workers
    settings = Settings(workers=workers, threads=args.threads, command=_command_line(args, plan, workers, args.threads))
    cancel, display = threading.Event(), _Display()

    def on_sigint(signum, frame) -> None:
        if cancel.is_set():
            raise KeyboardInterrupt
        cancel.set()
        display.write("stopping at the next safe point (collect: the episodes in flight are dropped; train: a "
                      "checkpoint is written; bench: after the trial in progress); Ctrl-C again to stop at once")

    try:
        with on_ctrl_c(on_sigint):
            stopped = run_reproduce(args.out, plan, settings, on_event=display, cancel=cancel)
    except KeyboardInterrupt:
        stopped = True
    finally:
        display.close()
    if stopped:
        print(f"stopped; resume with the same command: {settings.command}", file=sys.stderr)
        return 130
    report = args.out / "report.md"
    print(report.read_text(encoding="utf-8"), end="")
    print(f"wrote {report} and {args.out / 'report.json'}")
    return 0
