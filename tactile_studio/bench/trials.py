"""The benchmark's trials: one goal and every controller's run toward it, in this process or in
worker processes.

A trial ``i`` depends only on the config and ``i``: its goal is drawn from a reset seeded
``[seed, i, 0]``, every run starts from a reset seeded ``[seed, i, 1]`` and plans with
``[seed, i, 2]``, and a simulated rig's reset restores all of its state (the world, the
stage's scatter, the gel's memory, the camera's clock and noise). So the trials can run in
any order and in any process: ``workers=N`` gives the same numbers as ``workers=1``
(tests/test_bench.py checks it), N times faster on N free cores.

Workers are spawned (not forked: torch and MuJoCo hold threads), each opens its own rig and
receives the predictor once; they return each trial's per-controller entries (the numbers
the tables are made of) and write the runs' folders themselves.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from tactile_studio.bench.goals import make_goal
from tactile_studio.control.episode import run_episode
from tactile_studio.control.mpc import default_threads
from tactile_studio.control.records import write_run
from tactile_studio.control.registry import MPC_CONTROLLERS, PLANNERS, build_controller, mpc_config
from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.rig import open_rig, sim_spec
from tactile_studio.rig.sim.bench import BenchEffects


def default_workers() -> int:
    """One benchmark worker per core (``bench --workers``, ``reproduce --workers``)."""
    return max(1, os.cpu_count() or 1)


def threads_per_worker(workers: int) -> int:
    """Torch threads for each of ``workers`` benchmark workers: the default for its share of the
    cores (:func:`~tactile_studio.control.mpc.default_threads`), so the workers do not oversubscribe."""
    return default_threads(max(1, (os.cpu_count() or 1) // workers))


@dataclass
class Trial:
    """One trial's outcome: per controller, its entry (the numbers of results.json) and, for
    the planners, the replan times."""

    index: int
    entries: dict[str, dict]
    replan_s: dict[str, list[float]]


def open_bench_rig(cfg):
    """The benchmark's rig: ``sim:<task>:<level>``, or the bench level with only ``cfg.effects``."""
    if cfg.effects is None:
        return open_rig(sim_spec(cfg.task, cfg.level), seed=cfg.seed)
    from tactile_studio.rig.sim.rig import open_sim_rig

    return open_sim_rig(cfg.task, level="bench", seed=cfg.seed, effects=BenchEffects(enabled=frozenset(cfg.effects)))


def make_controller(name: str, cfg, predictor, rng: np.random.Generator, rig=None):
    """The benchmark's ``name`` controller (:func:`tactile_studio.control.registry.build_controller`);
    ``rig``: the benchmark's rig (the oracle plans with its physics)."""
    mpc = mpc_config(name, base=cfg.mpc, plus=cfg.plus) if name in MPC_CONTROLLERS else None
    return build_controller(name, task=cfg.task, level=cfg.level, predictor=predictor, rng=rng, mpc=mpc,
                            centroid_step_mm=cfg.centroid_step_mm, centroid_gain_mm_per_px=cfg.centroid_gain_mm_per_px,
                            rig=rig)


def lifted_and_pressed(centroids_mm: np.ndarray) -> bool:
    """Whether a run left contact and pressed again: a frame after the first without a contact
    (the simulator's truth centroid is NaN) followed by one with a contact."""
    touching = np.isfinite(np.asarray(centroids_mm, dtype=float)).all(axis=1)
    left = np.flatnonzero(~touching[1:]) + 1
    return bool(left.size and touching[left[0]:].any())


def run_trial(rig, cfg, predictor, index: int, out: Path | None) -> Trial:
    """Trial ``index`` of ``cfg`` on ``rig``: draw the goal, run every controller, write the runs
    under ``out/runs/<controller>/ep_XXX`` (if ``out`` and ``cfg.save_runs``)."""
    goal = make_goal(rig, np.random.default_rng([cfg.seed, index, 0]), goal_cfg=cfg.goals, run_cfg=cfg.run)
    entries: dict[str, dict] = {}
    replan: dict[str, list[float]] = {}
    for name in cfg.controllers:
        controller = make_controller(name, cfg, predictor, np.random.default_rng([cfg.seed, index, 2]), rig)
        record = run_episode(rig, controller, goal.image, config=cfg.run,
                             rng=np.random.default_rng([cfg.seed, index, 1]), goal_truth=goal.truth)
        record.info.update({"episode": index, "seed": cfg.seed, "goal_attempts": goal.attempts,
                            "start_truth": goal.start_truth})
        run_dir = None
        if out is not None and cfg.save_runs:
            run_dir = write_run(out / "runs" / name / f"ep_{index:03d}", record)
        if record.info.get("failed"):  # the steps so far are written; the benchmark cannot go on
            raise RecordingError(f"trial {index}: the {name} run failed after {record.steps} steps: "
                                 f"{record.info['failed']}" + (f" (its steps: {run_dir})" if run_dir else ""))
        m = record.metrics
        final = m.get("final_truth") or {}
        faces = record.arrays.get("truth_die_face")  # the die's top face at every observation of the run
        entries[name] = {"l2_mm": m["l2_mm"], "mse": m["mse"], "success": m["success"],
                         "goal_face": goal.truth["die_top_face"], "final_face": final.get("die_top_face"),
                         "deflection_err_deg": m.get("deflection_err_deg"),
                         "tipped": None if faces is None or len(faces) == 0 else bool(np.any(faces != faces[0])),
                         "goal_lifts": goal.repositions > 0,
                         "lifted_and_pressed": lifted_and_pressed(record.arrays["truth_centroid_mm"]),
                         "run": None if run_dir is None else str(run_dir.relative_to(out))}
        if name in PLANNERS:
            replan[name] = record.arrays["replan_s"][record.arrays["planned"]].tolist()
    return Trial(index, entries, replan)


def run_trials(cfg, predictor, out: Path | None, *, workers: int = 1, threads: int | None = None,
               on_trial: Callable[[Trial], None] | None = None) -> list[Trial]:
    """Every trial of ``cfg``, in order of index; ``on_trial`` hears each as it finishes (with
    several workers, in the order they finish).

    Args:
        workers: processes; 1 runs here on one rig.
        threads: torch intra-op threads in each worker (default: this process's count).
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"the benchmark's workers must be a positive integer, got {workers!r}")
    workers = min(workers, cfg.episodes)
    trials = []
    stream = _here(cfg, predictor, out) if workers == 1 else _in_workers(cfg, predictor, out, workers, threads)
    for trial in stream:
        trials.append(trial)
        if on_trial is not None:
            on_trial(trial)
    return sorted(trials, key=lambda t: t.index)


def _here(cfg, predictor, out) -> Iterator[Trial]:
    with open_bench_rig(cfg) as rig:
        for i in range(cfg.episodes):
            yield run_trial(rig, cfg, predictor, i, out)


# ---------------------------------------------------------------------- worker processes
_WORKER: dict = {}  # in a worker: its rig, config, predictor and output folder


def _start_worker(cfg, predictor, out, threads: int) -> None:
    torch.set_num_threads(threads)
    _WORKER.update(cfg=cfg, predictor=predictor, out=out, rig=open_bench_rig(cfg))


def _worker_trial(index: int) -> Trial:
    w = _WORKER
    return run_trial(w["rig"], w["cfg"], w["predictor"], index, w["out"])


def _in_workers(cfg, predictor, out, workers: int, threads: int | None) -> Iterator[Trial]:
    threads = torch.get_num_threads() if threads is None else threads
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                  initializer=_start_worker, initargs=(cfg, predictor, out, threads))
    try:
        futures = [pool.submit(_worker_trial, i) for i in range(cfg.episodes)]
        for future in cf.as_completed(futures):
            yield future.result()
    finally:  # an error or Ctrl-C: drop the trials not started, wait for the running ones
        pool.shutdown(wait=True, cancel_futures=True)
