"""Which goals took a lift, and which runs lifted and pressed again, for a bench directory written
before the benchmark recorded it (issue 26).

Each goal is drawn again from its seed (``[seed, i, 0]``, as ``bench`` drew it) to learn how many
lift-reposition-press cycles it took; the redrawn goal image must equal the recorded one, so the
answer is the benchmark's own. Then, per controller: on the goals that took a lift, the runs that
left contact and pressed again (``bench.trials.lifted_and_pressed``) and, where a deflection is
scored (the stick), the runs that ended within 3 degrees of the goal's; and the same counts over
all goals.

Usage (from the repository root)::

    python benchmarks/lift_report.py BENCH_DIR [--task stick] [--seed 0] [--level bench]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from tactile_studio.bench.goals import make_goal
from tactile_studio.bench.table1 import DEFLECTION_REACHED_DEG, lift_goal_counts
from tactile_studio.bench.trials import lifted_and_pressed
from tactile_studio.control.records import read_image, read_run
from tactile_studio.rig import open_rig
from tactile_studio.rig.factory import sim_spec


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bench_dir", type=Path)
    p.add_argument("--task", default="stick", choices=("ball", "stick", "die"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--level", default="bench")
    args = p.parse_args(argv)
    runs = args.bench_dir / "runs"
    controllers = sorted(d.name for d in runs.iterdir() if d.is_dir())
    episodes = sorted(d.name for d in (runs / controllers[0]).iterdir() if d.name.startswith("ep_"))
    entries: dict[str, list[dict]] = {c: [] for c in controllers}  # per controller, as bench's trials write them
    with open_rig(sim_spec(args.task, args.level), seed=args.seed) as rig:
        for name in episodes:
            i = int(name[3:])
            goal = make_goal(rig, np.random.default_rng([args.seed, i, 0]))
            recorded = read_image(runs / controllers[0] / name / "goal.png")
            if not np.array_equal(recorded, goal.image):
                raise SystemExit(f"goal {i} drawn again differs from the recorded one: another seed, level or "
                                 "physics than the benchmark's")
            for c in controllers:
                record = read_run(runs / c / name)
                entries[c].append({"goal_lifts": goal.repositions > 0,
                                   "lifted_and_pressed": lifted_and_pressed(record.arrays["truth_centroid_mm"]),
                                   "deflection_err_deg": record.metrics.get("deflection_err_deg")})
    took_lift = sum(e["goal_lifts"] for e in entries[controllers[0]])
    print(f"{args.bench_dir}: {len(episodes)} goals, {took_lift} took a lift")
    for c, eps in entries.items():
        lifts = lift_goal_counts(eps) or {"lifted_and_pressed": 0}
        everywhere = lift_goal_counts([{**e, "goal_lifts": True} for e in eps])
        print(f"{c:11s} on the goals that took a lift: lifted and pressed again {lifts['lifted_and_pressed']}, "
              f"within {DEFLECTION_REACHED_DEG:g} deg {lifts.get('deflection_reached', 'n/a')}; on all goals: "
              f"{everywhere['lifted_and_pressed']} and {everywhere.get('deflection_reached', 'n/a')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
