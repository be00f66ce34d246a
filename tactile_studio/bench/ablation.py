"""What each bench-level effect alone does to a controller: the ablation table.

For each task, the bench level with *one* effect on (the task's object effect, or the gel,
the camera or the stage), with none (the bench level's code paths, no effect: the ideal physics) and with all, on the
same number of held-out goals (seed ``ABLATION_SEED``: neither the benchmark's 0 nor the
centroid tuning's salted seeds); each variant makes its own goals on its own physics, as a
user would. Reported: median final L2 (die: success rate) per controller.

    tactile-studio bench --ablation --task all --episodes 10 --controllers centroid,mpc_plus --out DIR
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from tactile_studio.bench.table1 import LABELS, BenchConfig, run_task
from tactile_studio.fileio import atomic_write_bytes
from tactile_studio.rig.sim.bench import EFFECTS
from tactile_studio.tasks import task_spec

ABLATION_SEED = 2
SHARED = ("gel", "camera", "stage")  # the effects every task has; each task has its own object's too
COLUMNS = ("none", "object", *SHARED, "all")


def variants(task: str) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """(column, effects on) for a task: none, its object's effect alone, each shared effect alone, all."""
    return (("none", ()), ("object", (task,)), *((e, (e,)) for e in SHARED), ("all", EFFECTS))


def run_ablation(tasks: list[str], base: BenchConfig, out_dir: Path, *, load: Callable[[str, str], object] | None,
                 progress: Callable[[str, str], None] | None = None, workers: int = 1) -> dict:
    """Every variant of :func:`variants` on every task; writes ``ablation.json`` and ``ablation.md``."""
    from tactile_studio.model.checkpoint import bundled_name

    out = Path(out_dir)
    table: dict = {}
    for task in tasks:
        predictor = None
        if load is not None and any(c.startswith("mpc") for c in base.controllers):
            predictor = load(bundled_name(task, "bench"), task)
        for name, effects in variants(task):
            cfg = replace(base, task=task, level="bench", effects=effects, seed=ABLATION_SEED, save_runs=False)
            result = run_task(cfg, predictor, None, model_name=bundled_name(task, "bench"), workers=workers)
            table.setdefault(task, {})[name] = {
                c: {"median_l2_mm": r["median_l2_mm"], "success_rate": r["success_rate"]}
                for c, r in result["controllers"].items()}
            if progress is not None:
                progress(task, name)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "ablation.json", lambda f: f.write(json.dumps(table, indent=2).encode()))
    text = ablation_markdown(table, base.controllers)
    atomic_write_bytes(out / "ablation.md", lambda f: f.write(text.encode()))
    return table


def ablation_markdown(table: dict, controllers: tuple[str, ...]) -> str:
    """One row per task and controller, one column per variant."""
    names = list(COLUMNS)
    lines = ["| task | controller | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for task, row in table.items():
        for c in controllers:
            cells = []
            for name in names:
                r = row[name][c]
                if task_spec(task).metric == "face":
                    cells.append("-" if r["success_rate"] is None else f"{100 * r['success_rate']:.0f} %")
                else:
                    cells.append("-" if r["median_l2_mm"] is None else f"{r['median_l2_mm']:.2f}")
            lines.append(f"| {task} | {LABELS[c]} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Median final L2 [mm] (die: success rate); `none`: the bench level with no effect on, "
                 "`object`: the task's own object effect alone (stick cap, ball friction, die), then each "
                 "shared effect alone, `all`: the bench level.")
    return "\n".join(lines) + "\n"
