"""Runs in task units and the Review tab's comparison, without a browser.

A goal captured on the simulator carries its ground truth into the run (l2_mm from the
benchmark's own final_metrics, die success); an uploaded goal's run says why it has none;
runs toward the same goal are grouped, tabled and drawn side by side.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tactile_studio.control.episode import RigSession, RunConfig
from tactile_studio.control.goals import GoalStore, capture_truth
from tactile_studio.control.records import final_metrics, read_run, truth_dict
from tactile_studio.errors import ConfigError
from tactile_studio.rig import open_rig
from tactile_studio.studio import job_defs
from tactile_studio.studio.compare import compare_table, compare_view, distance_curve, group_runs, run_row
from tactile_studio.studio.recordings import list_entries, run_rows, run_view
from tactile_studio.studio.workspace import goal_digest
from tests.support import run_job


@pytest.fixture
def ball_goal(tmp_path):
    """sim:ball pressed into the ball, a goal captured there with the truth (as the Goals tab does),
    then the sensor moved 2 mm so a run has somewhere to go."""
    rig = open_rig("sim:ball")
    session = RigSession(rig, RunConfig())
    session.start(np.random.default_rng(3))
    store = GoalStore(tmp_path / "goals")
    goal = store.save(rig.sensor.read(), name="ball-goal", position_mm=rig.stage.position_mm, rig=rig.spec,
                      task=rig.task, truth=capture_truth(rig))
    yield rig, store, goal
    rig.close()


def test_a_captured_goal_records_the_simulators_truth(ball_goal):
    rig, store, goal = ball_goal
    meta = json.loads((store.folder / "ball-goal.json").read_text())
    assert meta["task"] == "ball" and meta["source"] == "capture"
    truth = meta["truth"]
    assert len(truth["centroid_mm"]) == 2 and truth["die_top_face"] is None and truth["force_n"] > 0
    assert len(truth["object_pos_mm"]) == 3 and len(truth["object_quat"]) == 4
    # the sidecar's truth is what the run is scored with: the same keys as the benchmark's goals
    assert set(truth_dict(rig.ground_truth())) <= set(truth)
    assert store.get("ball-goal").truth["centroid_mm"] == pytest.approx(truth["centroid_mm"])


def test_runs_toward_a_captured_goal_report_mm_and_compare_side_by_side(ball_goal, tmp_path):
    rig, store, goal = ball_goal
    runs = tmp_path / "runs"
    goal_path = store.folder / "ball-goal.png"
    centroid = run_job(job_defs.make_centroid_job(rig, goal_path, steps=3, run_dir=runs / "centroid-1", seed=0))
    mpc = run_job(job_defs.make_mpc_job(rig, goal_path, None, steps=2, cem_samples=10, cem_iters=1,
                                     run_dir=runs / "mpc-1", seed=0))
    for status in (centroid, mpc):
        assert isinstance(status.result["l2_mm"], float) and status.result["goal"] == "ball-goal"
        assert " mm" in status.progress["text"]  # the job's last line says the result in mm
    meta = json.loads((runs / "centroid-1" / "run.json").read_text())
    assert isinstance(meta["metrics"]["l2_mm"], float) and "l2_missing" not in meta["metrics"]
    assert meta["goal_truth"]["centroid_mm"] == pytest.approx(goal.truth["centroid_mm"])
    assert meta["info"]["goal"]["name"] == "ball-goal" and meta["info"]["goal"]["source"] == "capture"
    record = read_run(runs / "centroid-1")
    # the one formula: the run's l2_mm is final_metrics' own, on the recorded truths
    again = final_metrics(record.goal, record.arrays["frames"][-1], record.goal_truth, record.metrics["final_truth"])
    assert again["l2_mm"] == pytest.approx(meta["metrics"]["l2_mm"])
    assert meta["info"]["goal_digest"] == goal_digest(record.goal_model)

    # Review: each run names its goal and its result; the per-step distance is in mm
    labels = [e.option for e in list_entries(tmp_path / "datasets", runs)]
    assert any(lbl.startswith("run: centroid-1 · centroid → ball-goal, ") and lbl.endswith(" mm") for lbl in labels)
    ylabel, values = distance_curve(record)
    assert ylabel.endswith("[mm]") and len(values) == 4 and values[-1] == pytest.approx(meta["metrics"]["l2_mm"])
    image, text = run_view(runs / "mpc-1")
    assert "goal: **ball-goal**" in text and "final L2 to the goal" in text and image.dtype == np.uint8

    # both runs toward the same goal form one group, compared in a table and side by side
    groups = group_runs(run_rows(runs))
    assert len(groups) == 1
    rows = next(iter(groups.values()))
    assert [r.controller for r in rows] == ["centroid", "mpc"]
    finals, plot, table = compare_view(rows, [read_run(r.path) for r in rows])
    assert "| 1 | centroid-1 | centroid |" in table and "| 2 | mpc-1 | mpc |" in table
    assert finals.shape[1] < 900 and finals.dtype == np.uint8 and plot.dtype == np.uint8 and plot.ndim == 3


def test_an_uploaded_goal_has_no_truth_and_its_run_says_so(tmp_path):
    rig = open_rig("sim:ball")
    try:
        RigSession(rig, RunConfig()).start(np.random.default_rng(5))
        store = GoalStore(tmp_path / "goals")
        store.save(rig.sensor.read(), name="up", rig=rig.spec, source="upload", task="ball")
        status = run_job(job_defs.make_centroid_job(rig, store.folder / "up.png", steps=1, run_dir=tmp_path / "r",
                                                 seed=0))
    finally:
        rig.close()
    assert status.result["l2_mm"] is None and "no L2 in mm" in status.progress["text"]
    metrics = json.loads((tmp_path / "r" / "run.json").read_text())["metrics"]
    assert metrics["l2_mm"] is None and "uploaded" in metrics["l2_missing"] and "no ground truth" in metrics["l2_missing"]
    row = run_row(tmp_path / "r", tmp_path)
    assert row.result().startswith("MSE ") and "uploaded" in compare_table([row])


def test_a_ball_goal_is_refused_on_the_stick(tmp_path):
    store = GoalStore(tmp_path / "goals")
    store.save(np.zeros((240, 320, 3), np.uint8), name="ball-1", rig="sim:ball", task="ball")
    rig = open_rig("sim:stick")
    try:
        for make in (lambda: job_defs.make_centroid_job(rig, store.folder / "ball-1.png", steps=1, run_dir=tmp_path / "x"),
                     lambda: job_defs.make_mpc_job(rig, store.folder / "ball-1.png", None, steps=1, cem_samples=4,
                                                   cem_iters=1, run_dir=tmp_path / "y")):
            with pytest.raises(ConfigError, match="the ball task.*the stick task"):
                make()
    finally:
        rig.close()


def test_metrics_say_why_there_is_no_l2():
    img = np.zeros((48, 64, 3), np.uint8)
    assert "no ground truth" in final_metrics(img, img, None, {"centroid_mm": [0, 0]})["l2_missing"]
    assert "rig has no ground truth" in final_metrics(img, img, {"centroid_mm": [0, 0]}, None)["l2_missing"]
    assert "final frame shows no contact" in final_metrics(img, img, {"centroid_mm": [0, 0]},
                                                           {"centroid_mm": None})["l2_missing"]
    m = final_metrics(img, img, {"centroid_mm": [0.0, 0.0], "die_top_face": 3},
                      {"centroid_mm": [3.0, 4.0], "die_top_face": 3})
    assert m["l2_mm"] == pytest.approx(5.0) and m["success"] is True and "l2_missing" not in m
