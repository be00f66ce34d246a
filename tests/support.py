"""Small helpers the studio's tests share: a free port, a polling wait, a job run to its end, and
a workspace with a ball goal and centroid runs toward it."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout_s: float = 30.0, what: str = "condition", *, poll_s: float = 0.05):
    """Poll ``predicate`` until it returns something truthy (returned), or fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def run_job(job, timeout_s: float = 120.0):
    """Run one studio job on a fresh JobRunner to its end; its final status (it must be done)."""
    from tactile_studio.studio.job_runner import JobRunner

    runner = JobRunner()
    runner.submit(job)
    status = runner.wait(timeout_s)
    assert status.state == "done", status.error
    return status


def ball_goal_and_runs(root: Path, runs: dict[str, int], *, steps: int = 2) -> None:
    """Under ``root``: a goal ``ball-goal`` captured on sim:ball after a run's start (reset, press)
    with the simulator's truth, as the Goals tab does, and a centroid run toward it per ``runs``
    entry (run folder name -> reset seed), made in that order (distinct modification times)."""
    import numpy as np

    from tactile_studio.control.episode import RigSession, RunConfig
    from tactile_studio.control.goals import GoalStore, capture_truth
    from tactile_studio.rig import open_rig
    from tactile_studio.studio import job_defs

    rig = open_rig("sim:ball")
    try:
        RigSession(rig, RunConfig()).start(np.random.default_rng(3))
        store = GoalStore(root / "goals")
        store.save(rig.sensor.read(), name="ball-goal", position_mm=rig.stage.position_mm, rig=rig.spec,
                   task=rig.task, truth=capture_truth(rig))
        for name, seed in runs.items():
            run_job(job_defs.make_centroid_job(rig, store.folder / "ball-goal.png", steps=steps,
                                               run_dir=root / "runs" / name, seed=seed))
            time.sleep(0.02)  # distinct modification times: the Review lists runs oldest first
    finally:
        rig.close()


@contextlib.contextmanager
def cpu_load(processes: int):
    """``processes`` busy Python processes for the duration of the block (a CPU load made on purpose)."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(processes)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()
