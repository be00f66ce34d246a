"""``tactile-studio bench``: the paper's Table 1 and Figs. 5-6 on the simulated rig."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from tactile_studio.errors import ConfigError
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL, LEVELS
from tactile_studio.tasks import TASK_NAMES as TASKS  # the leaf: no simulator loaded to parse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="reproduce Table 1: tactile MPC vs the centroid baseline on the simulated rig",
        description="For each episode, make a goal as a user would (press, random in-contact moves, "
        "capture), reset to another random start, and run every controller on it: tactile MPC, "
        "tactile MPC with gradient refinement, an effort penalty and offset correction (mpc_plus, not in the paper), the paper's fixed-step centroid "
        "baseline and (not in the paper) the proportional centroid controller; write results.json, table1.md, fig_l2.png, fig_mse.png and every run "
        "under runs/.",
    )
    p.add_argument("--task", choices=[*TASKS, "all"], default="ball")
    p.add_argument("--level", choices=LEVELS, default=DEFAULT_LEVEL,
                   help=f"the simulator level (default {DEFAULT_LEVEL}; ideal: the first, easier rig)")
    p.add_argument("--episodes", type=int, default=30, help="trials per task (default 30, as the paper)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="output directory (must not exist yet)")
    p.add_argument("--model", default=None, help="predictor name or checkpoint (default: the task's bundled model)")
    p.add_argument("--controllers", default="mpc,mpc_plus,centroid,centroid_p",
                   help="comma-separated subset of: mpc (the paper's CEM planner), mpc_plus (the same plus gradient "
                   "refinement of CEM's best plans, a control-effort penalty and offset correction, not in the paper), centroid (the paper's fixed-step baseline), "
                   "centroid_p (proportional, not in the paper) (default all four)")
    p.add_argument("--steps", type=int, default=20, help="control steps per episode (default 20)")
    p.add_argument("--samples", type=int, default=None, help="CEM samples per iteration (default 100, paper text)")
    p.add_argument("--iterations", type=int, default=None, help="CEM iterations (default 3)")
    p.add_argument("--refine-steps", type=int, default=None,
                   help="the mpc_plus controller's Adam steps polishing CEM's best plans through the model (default 20)")
    p.add_argument("--action-penalty", type=float, default=None,
                   help="the mpc_plus controller's control-effort penalty on squared normalised actions (default 1e-3)")
    p.add_argument("--no-offset-correction", action="store_true",
                   help="the mpc_plus controller without its output-disturbance (offset) correction")
    p.add_argument("--off-contact", choices=("image", "hold"), default=None,
                   help="how the mpc_plus controller scores predicted frames off the object: image (by their pixel "
                        "error, the paper's cost) or hold (as the frame now: a lift is neither free nor forbidden)")
    p.add_argument("--init-std-z", type=float, default=None,
                   help="CEM's initial std of z actions, normalised (default: that of x and y, 0.5)")
    p.add_argument("--warm-start", action="store_true", help="iCEM warm start from the shifted previous plan")
    p.add_argument("--noise-beta", type=float, default=None, help="coloured CEM noise exponent (iCEM: 2-2.5)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes running episodes in parallel, with the same results (default: one per core)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch intra-op threads per worker (default: 1 on a machine with <= 2 cores, else half "
                        "the cores each worker has)")
    p.add_argument("--tune-centroid", action="store_true",
                   help="instead: grid-search the baseline's step length (fixed) and/or gain (proportional) "
                   "on held-out goals and print the scores")
    p.add_argument("--ablation", action="store_true",
                   help="the bench level with one effect at a time (and none, and all) on --episodes held-out "
                        "goals per task: what each effect does to --controllers (writes ablation.md)")
    p.add_argument("--tune-mode", choices=("fixed", "proportional", "both"), default="both",
                   help="with --tune-centroid: which centroid mode to tune (default both)")
    p.set_defaults(func=run)


def _parallelism(args: argparse.Namespace) -> tuple[int, int]:
    """(workers, torch threads per worker) from --workers and --threads, checked."""
    from tactile_studio.bench.trials import default_workers, threads_per_worker

    workers = default_workers() if args.workers is None else args.workers
    if workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {workers}")
    if args.threads is not None and args.threads < 1:
        raise ConfigError(f"--threads must be at least 1, got {args.threads}")
    return workers, args.threads if args.threads is not None else threads_per_worker(workers)


def _config(args: argparse.Namespace):
    from tactile_studio.bench.table1 import BenchConfig
    from tactile_studio.control import MPC_PLUS
    from tactile_studio.control.episode import RunConfig
    from tactile_studio.control.mpc import MPCConfig

    mpc = MPCConfig().overridden(
        warm_start=args.warm_start or None, init_std_z=args.init_std_z,
        cem={"samples": args.samples, "iterations": args.iterations, "noise_beta": args.noise_beta})
    plus = dict(MPC_PLUS)
    if args.refine_steps is not None:
        plus["refine_steps"] = args.refine_steps
    if args.action_penalty is not None:
        plus["action_penalty"] = args.action_penalty
    if args.no_offset_correction:
        plus["offset_correction"] = False
    if args.off_contact is not None:
        plus["off_contact"] = args.off_contact
    controllers = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    return BenchConfig(task="ball", level=args.level, episodes=args.episodes, seed=args.seed, controllers=controllers,
                       run=RunConfig(steps=args.steps), mpc=mpc, plus=plus)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    tasks = list(TASKS) if args.task == "all" else [args.task]
    if args.tune_centroid:
        return _tune(args, tasks)
    if args.ablation:
        return _ablation(args, tasks)
    from tactile_studio.bench.table1 import run_bench, table_markdown
    from tactile_studio.control.mpc import set_threads
    from tactile_studio.control.registry import load_model

    workers, threads = _parallelism(args)
    if args.out.exists() and any(args.out.iterdir()):
        raise ConfigError(f"{args.out} already holds files; choose a new --out")
    base = _config(args)
    workers = min(workers, base.episodes)
    threads = set_threads(threads)
    bar = tqdm(total=len(tasks) * base.episodes * len(base.controllers), unit="run", dynamic_ncols=True,
               file=sys.stdout)

    def on_run(task, episode, controller, entry):
        bar.update(1)
        l2 = entry["l2_mm"]
        bar.set_postfix_str(f"{task} ep {episode} {controller}: L2 {'n/a' if l2 is None else f'{l2:.2f}'} mm")

    try:
        results = run_bench(tasks, base, args.out, load=load_model, model=args.model, progress=on_run,
                            workers=workers)
    finally:
        bar.close()
    print(table_markdown(results))
    print(f"workers: {workers}, torch threads each: {threads}")
    for r in results:
        for name, s in r["replan_s_by_controller"].items():
            if s["median"] is not None:
                print(f"{r['task']}: {name} replan time median {s['median']:.3f} s, p90 {s['p90']:.3f} s "
                      f"({s['count']} replans)")
    print(f"wrote {args.out}")
    return 0


def _ablation(args: argparse.Namespace, tasks: list[str]) -> int:
    from tactile_studio.bench.ablation import ablation_markdown, run_ablation
    from tactile_studio.control.mpc import set_threads
    from tactile_studio.control.registry import load_model

    workers, threads = _parallelism(args)
    if args.out.exists() and any(args.out.iterdir()):
        raise ConfigError(f"{args.out} already holds files; choose a new --out")
    set_threads(threads)
    base = _config(args)
    table = run_ablation(tasks, base, args.out, load=load_model, workers=workers,
                         progress=lambda task, name: print(f"{task}: {name} done", flush=True))
    print(ablation_markdown(table, base.controllers))
    print(f"wrote {args.out}")
    return 0


def _tune(args: argparse.Namespace, tasks: list[str]) -> int:
    import json

    from tactile_studio.bench.tune_centroid import tune_centroid
    from tactile_studio.control.episode import RunConfig

    modes = ("fixed", "proportional") if args.tune_mode == "both" else (args.tune_mode,)
    unit = {"fixed": "signed step [mm]", "proportional": "gain [mm/px]"}

    def show(s):
        l2 = "n/a" if s.median_l2_mm is None else f"{s.median_l2_mm:8.3f}"
        rate = "" if s.success_rate is None else f"  {100 * s.success_rate:.0f} %"
        print(f"  {s.value:+6.2f}  {l2}  {s.median_mse:.5f}{rate}", flush=True)

    report: dict = {}
    for task in tasks:
        for mode in modes:
            print(f"{task} ({mode}): {unit[mode]}  median L2 [mm]  median MSE  success", flush=True)
            best, scores = tune_centroid(task, mode=mode, level=args.level, episodes=args.episodes, seed=args.seed,
                                         run_cfg=RunConfig(steps=args.steps), progress=show)
            print(f"{task} ({mode}): best {unit[mode]} {best.value:+.2f}", flush=True)
            report.setdefault(task, {})[mode] = {"best": best.value, "scores": [dataclasses.asdict(s) for s in scores]}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "centroid_tuning.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out / 'centroid_tuning.json'}")
    return 0
