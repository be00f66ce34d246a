"""``tactile-studio mpc``: drive the sensor toward a goal image and record the run.

The planner's defaults are :class:`~tactile_studio.control.mpc.MPCConfig`'s (CEM) and
:data:`~tactile_studio.control.MPC_PLUS` / ``MPC_PAPER`` (the additions), the same the
studio's Run MPC form starts from; ``--help`` reads them from there.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
from pathlib import Path

from tactile_studio.errors import ConfigError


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
    p.add_argument("--controller", choices=("mpc", "mpc_plus", "centroid", "centroid_p"), default="mpc",
                   help="mpc (default; the paper's planner), mpc_plus (with gradient refinement, an effort penalty "
                   "and offset correction, not in the paper), centroid (the paper's fixed-step baseline) or "
                   "centroid_p (proportional centroid controller, not in the paper)")
    p.add_argument("--steps", type=int, default=20, help="control steps (default 20, as the authors)")
    p.add_argument("--samples", type=int, default=None, help="CEM samples per iteration")
    p.add_argument("--iterations", type=int, default=None, help="CEM iterations")
    p.add_argument("--refine-steps", type=int, default=None,
                   help="polish CEM's best plans by this many Adam steps through the model (not in the paper)")
    p.add_argument("--action-penalty", type=float, default=None,
                   help="control-effort penalty on the plan's squared normalised actions (not in the paper)")
    p.add_argument("--warm-start", action="store_true", help="start CEM from the shifted previous plan (iCEM)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch intra-op threads (default: 1 on a machine with <= 2 cores, else half the cores)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None,
                   help="run directory to create (default recordings/runs/<date-time>_<controller>)")
    p.set_defaults(func=run)


def build_controller(args: argparse.Namespace, task: str | None, level: str | None = None):
    """The controller the arguments ask for."""

    import numpy as np

    from tactile_studio.control import MPC_PLUS
    from tactile_studio.control.centroid import CentroidConfig, CentroidController
    from tactile_studio.control.mpc import MPCConfig, TactileMPC

    if args.controller in ("centroid", "centroid_p"):
        mode = "fixed" if args.controller == "centroid" else "proportional"
        return CentroidController(CentroidConfig.for_task(task, mode=mode, level=level))
    from tactile_studio.model.checkpoint import bundled_name, load_predictor
    from tactile_studio.rig import MODEL_SIZE

    # The rig's task: a model trained on another object is refused, not run silently.
    predictor = load_predictor(args.model or bundled_name(task or "ball", level), task=task, image_size=MODEL_SIZE)
    base = MPCConfig(**MPC_PLUS) if args.controller == "mpc_plus" else MPCConfig()
    config = base.overridden(
        warm_start=args.warm_start or None, refine_steps=args.refine_steps, action_penalty=args.action_penalty,
        cem={"samples": args.samples, "iterations": args.iterations})
    return TactileMPC(predictor, config,
                      rng=np.random.default_rng([args.seed, 2]), task=task)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from tactile_studio.control.episode import RunConfig, goal_from_file, run_episode, write_run
    from tactile_studio.control.mpc import set_threads
    from tactile_studio.rig import open_rig

    if args.steps < 1:
        raise ConfigError(f"--steps must be at least 1, got {args.steps}")
    if args.threads is not None and args.threads < 1:
        raise ConfigError(f"--threads must be at least 1, got {args.threads}")
    out = args.out or Path("recordings/runs") / f"{_dt.datetime.now():%Y%m%d-%H%M%S}_{args.controller}"
    if out.exists():
        raise ConfigError(f"{out} already exists; runs are never overwritten")
    with open_rig(args.rig, seed=args.seed) as rig:
        goal, warning = goal_from_file(args.goal, rig.sensor.native_size)
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
        controller = build_controller(args, rig.task, getattr(rig, "level", None))
        if args.controller == "mpc":
            print(f"torch threads: {set_threads(args.threads)}")

        def on_step(step, answer, frame):
            a = answer.action_mm
            cost = "" if answer.cost is None else f" cost {answer.cost:.5f}"
            print(f"step {step:2d}: action ({a[0]:+.2f}, {a[1]:+.2f}, {a[2]:+.2f}) mm{cost} "
                  f"({answer.replan_s * 1e3:.0f} ms)")

        record = run_episode(rig, controller, goal, config=RunConfig(steps=args.steps),
                             rng=np.random.default_rng([args.seed, 1]), progress=on_step)
    write_run(out, record)
    m = record.metrics
    replan = record.info.get("replan_s_median")
    print(f"wrote {out}: final image MSE {m['mse']:.5f}"
          + (f", median replan {replan:.3f} s" if replan is not None and args.controller == "mpc" else ""))
    return 0
