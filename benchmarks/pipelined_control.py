"""Control at the bench's pace: a run's wall time per step, planning ahead or not, on held-out goals.

The simulated rig runs in real time (``PhysicsConfig.realtime``: a move takes the stage's
wall-clock time, 1200 mm/min on a smooth profile, as on the studio's simulator and on
hardware). Each held-out goal is run twice from the same start with the same planner seed:
once planning each step after the frame arrives (sequential), once planning the next step
while the stage moves and correcting that plan with the real frame (pipelined,
``run_episode(pipelined=True)``). Printed per mode, medians over all steps: the move (and
the frame after it), the whole step, the step beyond the move, the planner's time on the
critical path (``replan_s``), and per goal the final error (median L2; the stick's deflection
error; the die's success).

Goals are drawn from ``[HELD_OUT_SALT, i, k]``, a stream neither the benchmark (``[seed, i, k]``)
nor the centroid tuning (``[7919, seed, i, k]``) uses. The planner runs on one torch thread.

Usage (from the repository root)::

    python benchmarks/pipelined_control.py --task ball --episodes 6 [--controller mpc_plus]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from tactile_studio.bench.goals import make_goal
from tactile_studio.control.episode import RunConfig, run_episode
from tactile_studio.control.registry import build_controller, load_model
from tactile_studio.provenance import describe, environment
from tactile_studio.rig import open_rig

HELD_OUT_SALT = 104729  # goals no tuning and no benchmark stream has seen
MODES = {"sequential": False, "pipelined": True}


def run_mode(rig, predictor, goal, index: int, controller: str, pipelined: bool, steps: int):
    ctrl = build_controller(controller, task=rig.task, level=rig.level, predictor=predictor,
                            rng=np.random.default_rng([HELD_OUT_SALT, index, 2]))
    rig.world.config.realtime = True
    try:
        return run_episode(rig, ctrl, goal.image, config=RunConfig(steps=steps), goal_truth=goal.truth,
                           rng=np.random.default_rng([HELD_OUT_SALT, index, 1]), pipelined=pipelined)
    finally:
        rig.world.config.realtime = False


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="ball", choices=("ball", "stick", "die"))
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--controller", default="mpc_plus", choices=("mpc", "mpc_plus"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print(f"measured with {describe(environment())}", flush=True)
    predictor = load_model(None, args.task, "bench")
    per = {m: {"move": [], "step": [], "beyond": [], "replan": [], "l2": [], "deflection": [], "success": []}
           for m in MODES}
    started = time.perf_counter()
    with open_rig(f"sim:{args.task}", seed=0) as rig:
        for i in range(args.episodes):
            goal = make_goal(rig, np.random.default_rng([HELD_OUT_SALT, i, 0]))
            for mode, pipelined in MODES.items():
                record = run_mode(rig, predictor, goal, i, args.controller, pipelined, args.steps)
                a, m, r = record.arrays, record.metrics, per[mode]
                planned = a["planned"]
                r["move"] += a["move_s"][planned].tolist()
                r["step"] += a["step_s"][planned].tolist()
                r["beyond"] += (a["step_s"] - a["move_s"])[planned].tolist()
                r["replan"] += a["replan_s"][planned].tolist()
                r["l2"].append(m["l2_mm"])
                r["deflection"].append(m.get("deflection_err_deg"))
                r["success"].append(m.get("success"))
                print(f"goal {i} {mode:10s} L2 {m['l2_mm']:.3f} mm"
                      + ("" if m.get("deflection_err_deg") is None else f", deflection error {m['deflection_err_deg']:.1f} deg")
                      + ("" if m.get("success") is None else f", success {m['success']}")
                      + f"; step median {np.median(a['step_s'][planned]):.3f} s, move {np.median(a['move_s'][planned]):.3f} s",
                      flush=True)
    print(f"\n{args.task}, {args.controller}, {args.episodes} held-out goals x {args.steps} steps, real-time "
          f"simulator, 1 torch thread ({time.perf_counter() - started:.0f} s in all)")
    print("mode        move s  step s  step-move s  replan s  median L2 mm" + ("  deflection err deg" if args.task == "stick"
                                                                              else "  successes" if args.task == "die" else ""))
    for mode, r in per.items():
        extra = ""
        if args.task == "stick":
            extra = f"  {np.median([d for d in r['deflection'] if d is not None]):.2f}"
        elif args.task == "die":
            extra = f"  {sum(bool(s) for s in r['success'])}/{len(r['success'])}"
        print(f"{mode:11s} {np.median(r['move']):6.3f}  {np.median(r['step']):6.3f}  {np.median(r['beyond']):11.3f}  "
              f"{np.median(r['replan']):8.3f}  {np.median(r['l2']):12.3f}{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
