"""``tactile-studio mpc``: drive the sensor toward a goal image and record the run.

The planner's defaults are :class:`~tactile_studio.control.mpc.MPCConfig`'s (CEM) and
:data:`~tactile_studio.control.MPC_PLUS` / ``MPC_PAPER`` (the additions), the same the
studio's Run MPC form starts from; ``--help`` reads them from there.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
import threading
from pathlib import Path

from tactile_studio.commands import LazyChoices
from tactile_studio.commands.sigint import on_ctrl_c
from tactile_studio.errors import ConfigError
from tactile_studio.wording import for_cli


class _PlannerDefaults(argparse.HelpFormatter):
    """Shows the planner's defaults (from the configs, not copied here) in ``--help``."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.dest in ("samples", "iterations"):
            from tactile_studio.control.mpc import MPCConfig  # torch: only when help is printed

            text = f"{text} (default {getattr(MPCConfig().cem, action.dest)})"
        elif action.dest in ("refine_steps", "action_penalty"):
            from tactile_studio.control import MPC_PAPER, MPC_PLUS

            text = f"{text} (default: {MPC_PAPER[action.dest]:g} for mpc, {MPC_PLUS[action.dest]:g} for mpc_plus)"
        return text.replace("%", "%%")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "mpc", formatter_class=_PlannerDefaults,
        help="run tactile MPC (or the centroid baseline) toward a goal image and record the run",
        description="Start the rig as data collection does (reset, press into the object), then let "
        "the controller act for --steps steps toward the goal image, and write a run directory "
        "(goal, frames, actions, predictions, costs, timings, metrics).",
    )
    p.add_argument("--rig", default="sim:ball", help="sim:ball | sim:stick | sim:die (add :ideal or :bench; default bench) | path/to/rig.toml")
    p.add_argument("--goal", type=Path, required=True, help="goal image (PNG), native or 64x48")
    p.add_argument("--model", default=None,
                   help="predictor: a bundled name (ball, stick, die) or a checkpoint path (default: the rig's task)")
    p.add_argument("--controller", choices=LazyChoices("tactile_studio.control.registry", "ALL_CONTROLLERS"),
                   default="mpc", metavar="CONTROLLER",
                   help="mpc (default; the paper's planner), mpc_plus (with gradient refinement, an effort penalty "
                   "and offset correction, not in the paper), centroid (the paper's fixed-step baseline), "
                   "centroid_p (proportional centroid controller, not in the paper) or oracle (simulated rigs: "
                   "the paper's planner with the simulator as its model, a bound; CEM 2 x 24 by default)")
    p.add_argument("--steps", type=int, default=20, help="control steps (default 20, as the authors)")
    p.add_argument("--samples", type=int, default=None, help="CEM samples per iteration")
    p.add_argument("--iterations", type=int, default=None, help="CEM iterations")
    p.add_argument("--refine-steps", type=int, default=None,
                   help="polish CEM's best plans by this many Adam steps through the model (not in the paper)")
    p.add_argument("--action-penalty", type=float, default=None,
                   help="control-effort penalty on the plan's squared normalised actions (not in the paper)")
    p.add_argument("--warm-start", action="store_true", help="start CEM from the shifted previous plan (iCEM)")
    p.add_argument("--plan-ahead", choices=("auto", "on", "off"), default="auto",
                   help="plan the next step while the stage moves, corrected with the real frame when it arrives: "
                        "auto (default) where moves take wall-clock time (hardware; not the simulator, which "
                        "moves in milliseconds)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch intra-op threads (default: 1 on a machine with <= 2 cores, else half the cores)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None,
                   help="run directory to create (default recordings/runs/<date-time>_<controller>)")
    p.set_defaults(func=run)


def _overrides(args: argparse.Namespace):
    from tactile_studio.control.registry import PlannerOverrides

    return PlannerOverrides(samples=args.samples, iterations=args.iterations, warm_start=args.warm_start or None,
                            refine_steps=args.refine_steps, action_penalty=args.action_penalty)


def _ctrl_c_cancels(cancel: threading.Event):
    """The first Ctrl-C sets ``cancel`` (the run stops before its next move, lifts the sensor and
    is written); a second one interrupts at once."""
    def on_sigint(signum, frame):
        if cancel.is_set():
            raise KeyboardInterrupt
        cancel.set()
        print("\nstopping before the next move: the sensor is lifted and the run so far is written "
              "(Ctrl-C again to abort at once)", file=sys.stderr, flush=True)

    return on_ctrl_c(on_sigint)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from tactile_studio.control.episode import RunConfig, run_episode
    from tactile_studio.control.goals import goal_of_image
    from tactile_studio.control.records import RunRecord, goal_from_file, write_run
    from tactile_studio.control.registry import (
        MPC_CONTROLLERS,
        PLANNERS,
        build_controller,
        load_model,
        mpc_config,
        planning_threads,
    )
    from tactile_studio.rig import open_rig

    if args.steps < 1:
        raise ConfigError(f"--steps must be at least 1, got {args.steps}")
    if args.threads is not None and args.threads < 1:
        raise ConfigError(f"--threads must be at least 1, got {args.threads}")
    out = args.out or Path("recordings/runs") / f"{_dt.datetime.now():%Y%m%d-%H%M%S}_{args.controller}"
    if out.exists():
        raise ConfigError(f"{out} already exists; runs are never overwritten")
    planner = args.controller in PLANNERS
    needs_model = args.controller in MPC_CONTROLLERS
    cancel = threading.Event()
    with open_rig(args.rig, seed=args.seed) as rig, planning_threads(args.threads) as threads:
        level = getattr(rig, "level", None)
        goal, warning = goal_from_file(args.goal, rig.sensor.native_size)
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
        stored = goal_of_image(args.goal)  # a goal of the store: its sidecar says its task and truth
        if stored is not None and stored.task is not None and rig.task is not None and stored.task != rig.task:
            raise ConfigError(f"{args.goal} is goal {stored.name!r} of the {stored.task!r} task (captured on "
                              f"{stored.rig or 'an unknown rig'}); this rig is the {rig.task!r} task: capture a goal "
                              f"on this rig (tactile-studio goals capture --rig {args.rig})")
        goal_truth = stored.truth if stored is not None and rig.is_simulated else None
        predictor = load_model(args.model, rig.task, level) if needs_model else None
        controller = build_controller(
            args.controller, task=rig.task, level=level, predictor=predictor, rng=np.random.default_rng([args.seed, 2]),
            mpc=mpc_config(args.controller, _overrides(args)) if planner else None, rig=rig)
        if planner:
            print(f"torch threads: {threads}")

        def on_step(step, answer, frame):
            a = answer.action_mm
            cost = "" if answer.cost is None else f" cost {answer.cost:.5f}"
            print(f"step {step:2d}: action ({a[0]:+.2f}, {a[1]:+.2f}, {a[2]:+.2f}) mm{cost} "
                  f"({answer.replan_s * 1e3:.0f} ms)", flush=True)

        with _ctrl_c_cancels(cancel):
            record: RunRecord = run_episode(rig, controller, goal, config=RunConfig(steps=args.steps),
                                            rng=np.random.default_rng([args.seed, 1]), progress=on_step,
                                            cancel=cancel, goal_truth=goal_truth,
                                            pipelined={"auto": None, "on": True, "off": False}[args.plan_ahead])
    write_run(out, record)
    m = record.metrics
    replan = record.info.get("replan_s_median")
    print(f"wrote {out}: {record.steps} steps, final image MSE {m['mse']:.5f}"
          + (f", final centroid distance {m['l2_mm']:.2f} mm" if m.get("l2_mm") is not None else "")
          + (f", die {'on' if m['success'] else 'not on'} the goal face" if m.get("success") is not None else "")
          + (f", median replan {replan:.3f} s" if replan is not None and planner else ""))
    if record.info.get("failed"):
        end = record.info.get("end_position_mm")
        where = (f"the sensor was lifted to z {end[2]:.2f} mm" if end is not None
                 else "the sensor could not be lifted: check the machine")
        print(f"the run failed after {record.steps} of {args.steps} steps: {for_cli(record.info['failed'], args.rig)}; "
              f"{where}; "
              f"the steps so far are in {out}", file=sys.stderr)
        return 1
    if record.info.get("stopped"):
        print(f"the stage stopped the run: {for_cli(record.info['stopped'], args.rig)}", file=sys.stderr)
        return 1
    if record.info.get("cancelled"):
        print(f"cancelled after {record.steps} of {args.steps} steps", file=sys.stderr)
        return 130
    return 0
