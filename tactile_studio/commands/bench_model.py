"""``tactile-studio bench-model``: replan time of the fast and the paper predictor, side by side."""

from __future__ import annotations

import argparse
import os


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-model", help="time one MPC replan of the fast and the paper predictor",
                       description="CEM at the paper's budget (3 iterations x 100 samples, horizon 15) "
                       "with each predictor, alternately in one process; prints medians and the ratio.")
    p.add_argument("--fast-replans", type=int, default=20)
    p.add_argument("--paper-replans", type=int, default=3, help="each takes about a minute on a 2-core CPU")
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--planners", action="store_true",
                   help="instead: time the mpc and mpc_plus controllers with each task's bundled bench model "
                        "(alternately, --replans each)")
    p.add_argument("--replans", type=int, default=20, help="with --planners: replans per controller and task")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from tactile_studio.bench.model_speed import compare_replan_times
    from tactile_studio.control.mpc import set_threads
    from tactile_studio.provenance import describe

    if args.threads is not None:
        set_threads(args.threads)
    print(f"measured with {describe()}; load average {os.getloadavg()[0]:.1f}")
    if args.planners:
        return _planners(args)
    rows = compare_replan_times({"fast": args.fast_replans, "paper": args.paper_replans}, samples=args.samples)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"device cpu; CEM 3 x {args.samples} samples, horizon 15")
    print(f"{'config':7} {'params':>10} {'replans':>8} {'median s':>9} {'p90 s':>8}")
    for r in rows:
        print(f"{r.config:7} {r.parameters:10d} {r.replans:8d} {r.median_s:9.3f} {r.p90_s:8.3f}")
    fast, paper = rows
    print(f"paper / fast median replan time: {paper.median_s / fast.median_s:.0f}x")
    return 0


def _planners(args: argparse.Namespace) -> int:
    import torch

    from tactile_studio.bench.model_speed import compare_planners
    from tactile_studio.errors import ConfigError
    from tactile_studio.tasks import TASK_NAMES

    if args.replans < 1:
        raise ConfigError(f"--replans must be at least 1, got {args.replans}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; the bundled bench models; "
          "CEM 3 x 100 samples (the paper's budget)")
    print(f"{'task':6} {'controller':10} {'replans':>8} {'median s':>9} {'p90 s':>8}")
    for task in TASK_NAMES:
        rows = compare_planners(task, replans=args.replans)
        for r in rows:
            print(f"{r.task:6} {r.controller:10} {r.replans:8d} {r.median_s:9.3f} {r.p90_s:8.3f}", flush=True)
        print(f"{task}: mpc_plus / mpc median replan time {rows[1].median_s / rows[0].median_s:.2f}x", flush=True)
    return 0
