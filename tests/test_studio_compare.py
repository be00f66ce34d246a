"""Fair comparisons (issue 25, item 5), without a browser: every run records where it started and
how often the travel box held its actions; Compare and the run review show both, and mark a die
goal that was the start face.
"""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from tactile_studio.control import ControlStep
from tactile_studio.control.episode import RigSession, RunConfig, run_episode
from tactile_studio.control.goals import GoalStore, capture_truth
from tactile_studio.control.records import (
    EDGE_HELD_MM,
    centroid_l2_mm,
    edge_held,
    read_run,
    start_metrics,
    write_run,
)
from tactile_studio.rig import open_rig
from tactile_studio.studio import job_defs
from tactile_studio.studio.compare import compare_table, group_runs, run_row
from tactile_studio.studio.goal_runs import RunGoal, load_run_goal, start_face_warning
from tactile_studio.studio.recordings import run_rows, run_summary
from tests.support import run_job


class Push:
    """A controller that asks for the same action every step (toward the travel box's edge)."""

    name = "push"

    def __init__(self, action_mm):
        self.action_mm = np.asarray(action_mm, dtype=float)

    def reset(self, goal, background) -> None:
        pass

    def act(self, obs) -> ControlStep:
        return ControlStep(action_mm=self.action_mm.copy())


def _goal_on(rig, store: GoalStore, name: str, seed: int):
    """A goal captured right after a run's start (reset, press) from ``seed``, as the Goals tab does."""
    RigSession(rig, RunConfig()).start(np.random.default_rng(seed))
    return store.save(rig.sensor.read(), name=name, position_mm=rig.stage.position_mm, rig=rig.spec, task=rig.task,
                      truth=capture_truth(rig))


def test_edge_held_counts_the_actions_the_box_cut_by_more_than_the_threshold():
    clips = np.array([[0.0, 0.0, 0.0], [0.0, EDGE_HELD_MM * 0.9, 0.0], [0.0, -4.0, 0.0], [1.0, 6.0, 0.0]])
    held = edge_held(clips)
    assert held == {"steps": 2, "of": 4, "x": 1, "y": 2, "z": 0, "threshold_mm": EDGE_HELD_MM}
    assert edge_held(np.zeros((0, 3)))["steps"] == 0


def test_a_run_pushed_against_the_travel_edge_is_flagged_and_one_inside_is_not(tmp_path):
    rig = open_rig("sim:ball")
    try:
        goal = rig.sensor.read()
        pushed = run_episode(rig, Push([0.0, 6.0, 0.0]), goal, config=RunConfig(steps=4),
                             rng=np.random.default_rng(1))
        inside = run_episode(rig, Push([0.5, 0.0, 0.0]), goal, config=RunConfig(steps=3),
                             rng=np.random.default_rng(1))
        y_max = rig.stage.limits.y_mm[1]
    finally:
        rig.close()
    # from y ~0 by +6 mm a step: 6, 12, then 14 (the box's edge) twice, the last asking 6 mm past it
    ys = pushed.arrays["positions_mm"][:, 1]
    assert ys[-1] == pytest.approx(y_max, abs=0.2)
    assert pushed.arrays["edge_clip_mm"].shape == (4, 3)
    assert pushed.metrics["edge_held"]["steps"] == 2 and pushed.metrics["edge_held"]["y"] == 2
    assert inside.metrics["edge_held"]["steps"] == 0
    a, b = write_run(tmp_path / "runs" / "pushed", pushed), write_run(tmp_path / "runs" / "inside", inside)
    assert "**2 of 4 actions held at the travel edge (y 2)**" in run_summary(a, read_run(a))
    assert "held at the travel edge" not in run_summary(b, read_run(b))
    table = compare_table([run_row(b, tmp_path / "runs"), run_row(a, tmp_path / "runs")])
    assert "| 0/3 | 3 |" in table and "| 2/4 (y) ⚠ | 4 |" in table
    assert "**held at the travel edge** (run 2)" in table
    assert json.loads((a / "run.json").read_text())["info"]["travel_mm"]["y"] == [-14.0, 14.0]


def test_every_run_records_its_start_by_the_final_metrics_formula(tmp_path):
    rig = open_rig("sim:ball")
    store = GoalStore(tmp_path / "goals")
    try:
        goal = _goal_on(rig, store, "ball-goal", seed=3)
        runs = tmp_path / "runs"
        goal_path = store.folder / "ball-goal.png"
        for name, seed in (("a", 7), ("b", 7), ("c", 8)):
            run_job(job_defs.make_centroid_job(rig, goal_path, steps=1, run_dir=runs / name, seed=seed))
    finally:
        rig.close()
    a, b, c = (read_run(runs / n) for n in "abc")
    for record in (a, b, c):
        start = record.metrics["start"]
        # the start: the first observation's truth, scored as the end is
        first = {"centroid_mm": record.arrays["truth_centroid_mm"][0].tolist()}
        assert start["l2_mm"] == pytest.approx(centroid_l2_mm(goal.truth, first), abs=1e-5)
        assert start["position_mm"] == pytest.approx(record.arrays["positions_mm"][0].tolist())
        assert "goal_on_start_face" not in start  # not a die
    # the same seed is the same start on a simulated rig (the studio's reset seed); another seed is not
    assert a.metrics["start"]["l2_mm"] == pytest.approx(b.metrics["start"]["l2_mm"], abs=1e-9)
    assert a.metrics["start"]["l2_mm"] != pytest.approx(c.metrics["start"]["l2_mm"], abs=1e-3)
    rows = next(iter(group_runs(run_rows(runs)).values()))
    table = compare_table(rows)
    assert "| L2 [mm] start → final |" in table
    assert f"| {a.metrics['start']['l2_mm']:.3f} → {a.metrics['l2_mm']:.3f} |" in table
    assert "starts: runs 1, 2 from seed 7; run 3 from seed 8" in table
    assert f"- start: **{a.metrics['start']['l2_mm']:.3f} mm** from the goal" in run_summary(runs / "a", a)


def test_runs_recorded_before_the_start_was_show_it_blank(tmp_path):
    rig = open_rig("sim:ball")
    try:
        record = run_episode(rig, Push([0.0, 6.0, 0.0]), rig.sensor.read(), config=RunConfig(steps=3),
                             rng=np.random.default_rng(2))
    finally:
        rig.close()
    del record.arrays["edge_clip_mm"]
    old = write_run(tmp_path / "runs" / "old", record)
    meta = json.loads((old / "run.json").read_text())
    for key in ("start", "edge_held"):  # as a run written before issue 25
        del meta["metrics"][key]
    del meta["info"]["travel_mm"]
    (old / "run.json").write_text(json.dumps(meta))
    row = run_row(old, tmp_path / "runs")
    assert row.start_l2_mm is None and row.start_mse is None and row.edge_held is None
    assert row.mse is not None and row.steps == 3  # its final metrics are still shown
    table = compare_table([row])
    line = next(ln for ln in table.splitlines() if ln.startswith("| 1 |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[3] == "- → -"  # no goal truth here: no L2 at either end
    assert cells[4] == f"- → {row.mse:.5f}" and cells[5] == "-"  # start blank, the final kept; edge held
    assert "start not recorded" in table
    assert "- start: not recorded" in run_summary(old, read_run(old))


def test_a_die_goal_on_the_start_face_is_marked_in_the_run_and_in_compare(tmp_path):
    rig = open_rig("sim:die")
    store = GoalStore(tmp_path / "goals")
    try:
        goal = _goal_on(rig, store, "die-start", seed=4)  # captured at the start: the start face on top
        warning = start_face_warning(rig, load_run_goal(rig, store.folder / "die-start.png"))  # before any run
        assert warning and f"face {goal.truth['die_top_face']} on top, the face the die starts on" in warning
        other = RunGoal(np.zeros((240, 320, 3), np.uint8), {"name": "x"}, {**goal.truth, "die_top_face": 7})
        assert start_face_warning(rig, other) is None
        lines = []
        job_defs.make_centroid_job(rig, store.folder / "die-start.png", steps=1, run_dir=tmp_path / "runs" / "die-0",
                                   seed=5).run(lines.append, threading.Event())
        assert "(warning: goal 'die-start' shows face" in lines[0]["text"]  # said as the run starts
        status = run_job(job_defs.make_centroid_job(rig, store.folder / "die-start.png", steps=1,
                                                  run_dir=tmp_path / "runs" / "die-1", seed=5))
    finally:
        rig.close()
    record = read_run(tmp_path / "runs" / "die-1")
    start_face = int(record.arrays["truth_die_face"][0])
    assert goal.truth["die_top_face"] == start_face
    assert record.metrics["start"]["goal_on_start_face"] is True
    assert "the goal is the die's start face" in status.progress["text"]  # said when the run ends
    assert "**the goal is the die's start face**" in run_summary(tmp_path / "runs" / "die-1", record)
    row = run_row(tmp_path / "runs" / "die-1", tmp_path / "runs")
    assert row.goal_on_start_face is True
    # one centroid step does not turn the die: a "success" that tests nothing, and marked so
    assert row.success is True and int(record.arrays["truth_die_face"][-1]) == start_face
    assert "success (goal = start face)" in compare_table([row]) and "(goal = start face)" in row.result()
    assert "**goal = the die's start face** (run 1)" in compare_table([row])


def test_start_metrics_mark_a_die_goal_only_when_its_face_is_the_start_face():
    img = np.zeros((48, 64, 3), np.uint8)
    on = start_metrics(img, img, {"centroid_mm": [0.0, 0.0], "die_top_face": 20},
                       {"centroid_mm": [3.0, 4.0], "die_top_face": 20}, [0.0, 0.0, 10.0])
    off = start_metrics(img, img, {"centroid_mm": [0.0, 0.0], "die_top_face": 7},
                        {"centroid_mm": [3.0, 4.0], "die_top_face": 20}, [0.0, 0.0, 10.0])
    assert on["goal_on_start_face"] is True and off["goal_on_start_face"] is False
    assert on["l2_mm"] == pytest.approx(5.0) and on["mse"] == 0.0 and on["position_mm"] == [0.0, 0.0, 10.0]
    hardware = start_metrics(img, img, None, None, np.zeros(3, np.float32))  # no truth: the image MSE only
    assert hardware["l2_mm"] is None and "goal_on_start_face" not in hardware


def test_compare_runs_each_chosen_controller_from_the_same_start(tmp_path):
    from types import SimpleNamespace

    from tactile_studio.errors import ConfigError
    from tactile_studio.studio.compare import NEW_START, run_goal_of, start_choices

    rig = open_rig("sim:ball")
    store = GoalStore(tmp_path / "goals")
    runs = tmp_path / "runs"
    try:
        _goal_on(rig, store, "ball-goal", seed=3)
        run_job(job_defs.make_centroid_job(rig, store.folder / "ball-goal.png", steps=2, run_dir=runs / "first", seed=7))
        rows = next(iter(group_runs(run_rows(runs)).values()))
        choices = start_choices(rows)
        assert list(choices.values()) == [7, None] and NEW_START in choices
        assert next(iter(choices)).startswith("run 1's start (centroid, seed 7, ")
        goal = run_goal_of(read_run(runs / "first"), "ball-goal")
        status = run_job(job_defs.make_same_start_job(rig, goal, ["centroid", "mpc"], seed=7, steps=1, runs_dir=runs))
    finally:
        rig.close()
    assert len(status.result["runs"]) == 2 and status.result["seed"] == 7
    group = group_runs(run_rows(runs))
    assert len(group) == 1  # the same goal image: one comparison
    rows = next(iter(group.values()))
    assert sorted(r.controller for r in rows) == ["centroid", "centroid", "mpc"]
    first = run_row(runs / "first", runs)
    for row in rows:  # every run started where the first did
        assert row.seed == 7 and row.start_l2_mm == pytest.approx(first.start_l2_mm, abs=1e-9)
    assert "different starts" not in compare_table(rows)
    assert goal.info["task"] == "ball" and goal.info["name"] == "ball-goal"
    with pytest.raises(ConfigError, match="the ball task.*the stick task"):
        stick = SimpleNamespace(stage=SimpleNamespace(state="idle"), is_simulated=True, task="stick", spec="sim:stick")
        job_defs.make_same_start_job(stick, goal, ["centroid"], seed=1, steps=1, runs_dir=runs)
    hardware = SimpleNamespace(stage=SimpleNamespace(state="idle"), is_simulated=False)
    with pytest.raises(ConfigError, match="simulated rig"):  # a real rig cannot be put back where a run began
        job_defs.make_same_start_job(hardware, goal, ["centroid"], seed=1, steps=1, runs_dir=runs)
    with pytest.raises(ConfigError, match="choose controllers"):
        job_defs.make_same_start_job(SimpleNamespace(stage=hardware.stage, is_simulated=True, task="ball"), goal, [],
                                     seed=1, steps=1, runs_dir=runs)
