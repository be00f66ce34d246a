"""The Table 1 benchmark on a tiny run with the fake predictor, and the commands' goal checks."""

import json

import cv2
import numpy as np
import pytest

from tactile_studio.bench.table1 import BenchConfig, _percentile, run_bench, run_task
from tactile_studio.cli import main
from tactile_studio.control.cem import CEMConfig
from tactile_studio.control.episode import RunConfig
from tactile_studio.control.mpc import MPCConfig
from tactile_studio.control.records import read_run
from tactile_studio.errors import ConfigError
from tactile_studio.rig import open_rig
from tests.fakes.predictors import ShiftPredictor

TINY = dict(episodes=2, run=RunConfig(steps=3), mpc=MPCConfig(cem=CEMConfig(samples=20)))


def check_schema(r, task, episodes, controllers):
    assert {"task", "episodes", "seed", "model", "controllers", "replan_s"} <= set(r)
    assert r["task"] == task and r["episodes"] == episodes and isinstance(r["seed"], int)
    assert isinstance(r["model"], str)
    assert set(r["controllers"]) == set(controllers)
    for c in r["controllers"].values():
        assert {"median_l2_mm", "median_mse", "success_rate", "episodes"} <= set(c)
        assert len(c["episodes"]) == episodes
        for e in c["episodes"]:
            assert {"l2_mm", "mse", "success"} <= set(e)
            assert isinstance(e["mse"], float) and (e["l2_mm"] is None or isinstance(e["l2_mm"], float))
            assert (e["success"] is None) == (task != "die")
        assert (c["success_rate"] is None) == (task != "die")
        assert c["median_mse"] is None or isinstance(c["median_mse"], float)
    assert set(r["replan_s"]) >= {"median", "p90"}


def test_ball_results_match_the_schema(tmp_path):
    with open_rig("sim:ball") as rig:
        predictor = ShiftPredictor(background=rig.sensor.background())
    results = run_task(BenchConfig(task="ball", seed=3, **TINY), predictor, tmp_path, model_name="fake-shift")
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(results))
    check_schema(on_disk, "ball", 2, ("mpc", "mpc_plus", "centroid", "centroid_p"))
    assert on_disk["model"] == "fake-shift" and on_disk["replan_s"]["median"] > 0
    assert on_disk["replan_s"] == on_disk["replan_s_by_controller"]["mpc"]
    assert on_disk["replan_s_by_controller"]["mpc_plus"]["count"] == on_disk["replan_s"]["count"]
    assert on_disk["config"]["centroid"]["mode"] == "fixed" and on_disk["config"]["centroid_p"]["mode"] == "proportional"
    assert on_disk["config"]["torch_threads"] >= 1
    for name in ("table1.md", "fig_l2.png", "fig_mse.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert cv2.imread(str(tmp_path / "fig_l2.png")).shape == (420, 640, 3)
    table = (tmp_path / "table1.md").read_text()
    assert "tactile MPC" in table and "centroid baseline (paper: fixed step)" in table
    assert "proportional centroid (not in the paper)" in table and "refinement, effort penalty, offset correction" in table
    assert read_run(tmp_path / on_disk["controllers"]["mpc_plus"]["episodes"][0]["run"]).controller == "mpc_plus"
    run = read_run(tmp_path / on_disk["controllers"]["mpc"]["episodes"][1]["run"])
    assert run.goal_truth["centroid_mm"] is not None and run.steps == 3
    # both controllers saw the same goal
    for name in ("centroid", "centroid_p"):
        other = read_run(tmp_path / on_disk["controllers"][name]["episodes"][1]["run"])
        np.testing.assert_array_equal(run.goal, other.goal)
        assert other.controller == name


def test_die_reports_a_success_rate_and_all_writes_a_combined_table(tmp_path):
    base = BenchConfig(episodes=1, run=RunConfig(steps=2), controllers=("centroid",))
    results = run_bench(["die", "stick"], base, tmp_path, load=None)
    check_schema(results[0], "die", 1, ("centroid",))
    die, stick = results[0]["controllers"]["centroid"], results[1]["controllers"]["centroid"]
    assert isinstance(die["success_rate"], float)
    # the die's runs that tipped it at all, from the face seen at every step; the stick's deflection error
    faces = read_run(tmp_path / "die" / die["episodes"][0]["run"]).arrays["truth_die_face"]
    assert die["tipped_runs"] == int(bool((faces != faces[0]).any()))
    assert stick["tipped_runs"] is None and stick["median_deflection_err_deg"] >= 0
    assert (tmp_path / "die" / "results.json").is_file() and (tmp_path / "stick" / "fig_mse.png").is_file()
    table = (tmp_path / "table1.md").read_text()
    assert "die: success" in table and "stick: median L2" in table
    assert f"; tipped in {die['tipped_runs']} |" in table and f"({stick['median_deflection_err_deg']:.1f}°)" in table


def test_bench_config_errors():
    with pytest.raises(ConfigError, match="task"):
        BenchConfig(task="cube")
    with pytest.raises(ConfigError, match="controllers"):
        BenchConfig(controllers=("pid",))
    with pytest.raises(ConfigError, match="centroid_step_mm"):
        BenchConfig(centroid_step_mm=0.0)


def test_centroid_overrides_and_thread_defaults():
    from tactile_studio.bench.table1 import centroid_config
    from tactile_studio.control.mpc import default_threads, set_threads

    cfg = BenchConfig(task="stick", centroid_step_mm=2.0, centroid_gain_mm_per_px=-0.75)
    fixed, prop = centroid_config("centroid", cfg), centroid_config("centroid_p", cfg)
    assert (fixed.mode, fixed.sign, fixed.step_mm) == ("fixed", 1, 2.0)
    assert (prop.mode, prop.gain_mm_per_px) == ("proportional", -0.75)
    assert default_threads(1) == 1 and default_threads(2) == 1 and default_threads(16) == 8
    import torch

    before = torch.get_num_threads()
    try:
        assert set_threads(1) == 1 and torch.get_num_threads() == 1
        with pytest.raises(ConfigError):
            set_threads(0)
    finally:
        torch.set_num_threads(before)


def test_mpc_command_refuses_bad_goal_images(tmp_path, capsys):
    (tmp_path / "notes.png").write_text("hello")
    assert main(["mpc", "--goal", str(tmp_path / "notes.png"), "--controller", "centroid",
                 "--out", str(tmp_path / "r")]) == 2
    assert "not an image" in capsys.readouterr().err
    cv2.imwrite(str(tmp_path / "square.png"), np.zeros((50, 50, 3), np.uint8))
    assert main(["mpc", "--goal", str(tmp_path / "square.png"), "--controller", "centroid",
                 "--out", str(tmp_path / "r")]) == 2
    assert "cannot be a frame" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_mpc_command_runs_the_baseline_and_resizes_with_a_warning(tmp_path, capsys):
    with open_rig("sim:ball") as rig:
        rig.press(0.6)
        goal = rig.sensor.read()
    cv2.imwrite(str(tmp_path / "goal.png"), cv2.cvtColor(cv2.resize(goal, (160, 120)), cv2.COLOR_RGB2BGR))
    assert main(["mpc", "--goal", str(tmp_path / "goal.png"), "--controller", "centroid", "--steps", "2",
                 "--out", str(tmp_path / "run")]) == 0
    captured = capsys.readouterr()
    assert "resized" in captured.err and "step  1" in captured.out
    assert read_run(tmp_path / "run").steps == 2


def test_bench_command_runs_a_subset_and_reports_threads(tmp_path, capsys):
    import torch

    before = torch.get_num_threads()
    try:
        assert main(["bench", "--task", "ball", "--episodes", "1", "--steps", "2", "--controllers", "centroid_p",
                     "--threads", "1", "--out", str(tmp_path / "b")]) == 0
    finally:
        torch.set_num_threads(before)
    out = capsys.readouterr().out
    assert "workers: 1, torch threads each: 1" in out and "proportional centroid (not in the paper)" in out
    results = json.loads((tmp_path / "b" / "results.json").read_text())
    check_schema(results, "ball", 1, ("centroid_p",))
    assert main(["bench", "--task", "ball", "--threads", "0", "--out", str(tmp_path / "c")]) == 2
    assert main(["bench", "--task", "ball", "--workers", "0", "--out", str(tmp_path / "c")]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err


def test_front_ends_start_from_the_tuned_mpc_config():
    """The bench and mpc commands once built CEMConfig() afresh and planned with the paper's
    initial std (1.0) instead of the tuned 0.5 that MPCConfig() documents."""
    from tactile_studio.cli import build_parser
    from tactile_studio.commands.bench import _config

    args = build_parser().parse_args(["bench", "--task", "ball", "--out", "x"])
    assert _config(args).mpc == MPCConfig()
    args = build_parser().parse_args(["bench", "--out", "x", "--samples", "40", "--refine-steps", "5"])
    cfg = _config(args)
    assert cfg.mpc.cem.samples == 40 and cfg.mpc.cem.init_std == MPCConfig().cem.init_std
    assert cfg.plus["refine_steps"] == 5


def test_mpc_plus_row_is_the_tuned_planner_and_mpc_the_papers():
    from tactile_studio.bench.trials import make_controller
    from tactile_studio.cli import build_parser
    from tactile_studio.commands.bench import _config
    from tactile_studio.control import MPC_PAPER, MPC_PLUS

    def fields(ctrl):
        return {k: getattr(ctrl.config, k) for k in MPC_PLUS}

    # even from an MPCConfig that has them on, the "mpc" row is the paper's planner
    cfg = BenchConfig(mpc=MPCConfig(**MPC_PLUS))
    plus = make_controller("mpc_plus", cfg, ShiftPredictor(), np.random.default_rng(0))
    plain = make_controller("mpc", cfg, ShiftPredictor(), np.random.default_rng(0))
    assert (fields(plus), plus.name) == (MPC_PLUS, "mpc_plus")
    assert (fields(plain), plain.name) == (MPC_PAPER, "mpc")
    args = build_parser().parse_args(["bench", "--out", "x", "--action-penalty", "0.002", "--no-offset-correction"])
    assert _config(args).plus == {**MPC_PLUS, "action_penalty": 0.002, "offset_correction": False}
    args = build_parser().parse_args(["bench", "--out", "x", "--action-penalty", "-1"])
    with pytest.raises(ConfigError, match="action_penalty"):
        _config(args)
    with pytest.raises(ConfigError, match="plus may set"):
        BenchConfig(plus={"horizon": 3})


def test_bench_refuses_a_model_of_another_task(tmp_path, capsys):
    from tactile_studio.control.registry import load_model

    assert load_model("ball", "ball").task == "ball"
    with pytest.raises(ConfigError, match="die"):
        load_model("die", "ball")
    assert main(["bench", "--task", "ball", "--model", "die", "--episodes", "1", "--out", str(tmp_path / "b")]) != 0
    assert "trained on the die task" in capsys.readouterr().err
    assert not (tmp_path / "b" / "results.json").exists()


def test_bench_stick_goals_can_need_a_lift_and_press_again():
    from tactile_studio.bench.goals import GoalConfig, default_repositions, make_goal

    with open_rig("sim:stick:bench", seed=0) as bench, open_rig("sim:stick:ideal", seed=0) as ideal:
        assert default_repositions(bench) == (0, 1) and default_repositions(ideal) == (0, 0)
        cfg = GoalConfig(moves=(0, 0), repositions=(1, 1), reposition_xy_mm=4.0)
        goal = make_goal(bench, np.random.default_rng(3), goal_cfg=cfg)
    # pressed, lifted, moved up to 4 mm per axis, pressed again, no drag: the imprint moved, the stick is upright
    moved = np.subtract(goal.truth["centroid_mm"], goal.start_truth["centroid_mm"])
    assert 0.5 < np.linalg.norm(moved) < 4.0 * np.sqrt(2) + 0.5, moved
    assert np.abs(goal.truth["stick_deflection_deg"]).max() < 1.0


def test_the_ablation_runs_each_effect_alone_and_writes_its_table(tmp_path):
    from tactile_studio.bench.ablation import COLUMNS, run_ablation

    base = BenchConfig(episodes=1, run=RunConfig(steps=2), controllers=("centroid",))
    table = run_ablation(["ball"], base, tmp_path, load=None)
    assert list(table["ball"]) == list(COLUMNS)
    assert all(isinstance(v["centroid"]["median_l2_mm"], float) for v in table["ball"].values())
    text = (tmp_path / "ablation.md").read_text()
    assert "| ball | centroid baseline" in text and json.loads((tmp_path / "ablation.json").read_text()) == table
    with pytest.raises(ConfigError, match="effects"):
        BenchConfig(level="ideal", effects=("gel",))


def test_trials_in_worker_processes_give_the_same_numbers_and_runs_as_one_process(tmp_path):
    """Each trial restarts the rig from its own seeds, so the order and the process do not matter:
    two spawned workers on the bench level give what one process gives, run folders included."""
    with open_rig("sim:ball") as rig:
        predictor = ShiftPredictor(background=rig.sensor.background())
    cfg = BenchConfig(task="ball", level="bench", episodes=3, seed=5, controllers=("mpc", "centroid"),
                      run=RunConfig(steps=3), mpc=MPCConfig(cem=CEMConfig(samples=12, iterations=2)))
    heard = []
    one = run_task(cfg, predictor, tmp_path / "one", workers=1)
    two = run_task(cfg, predictor, tmp_path / "two", workers=2,
                   progress=lambda task, i, name, entry: heard.append((task, i, name, entry["l2_mm"])))
    for name in cfg.controllers:
        assert two["controllers"][name]["episodes"] == one["controllers"][name]["episodes"]
    assert sorted(heard) == sorted(("ball", i, name, e["l2_mm"]) for name in cfg.controllers
                                   for i, e in enumerate(one["controllers"][name]["episodes"]))
    assert two["replan_s_by_controller"]["mpc"]["count"] == one["replan_s_by_controller"]["mpc"]["count"] == 3 * 2
    for i in range(3):
        a, b = (read_run(tmp_path / d / "runs" / "mpc" / f"ep_{i:03d}") for d in ("one", "two"))
        np.testing.assert_array_equal(a.goal, b.goal)
        np.testing.assert_array_equal(a.arrays["positions_mm"], b.arrays["positions_mm"])


def test_bench_workers_are_checked():
    from tactile_studio.bench.trials import run_trials

    with pytest.raises(ConfigError, match="workers must be a positive integer"):
        run_trials(BenchConfig(episodes=1, controllers=("centroid",)), None, None, workers=0)


def test_bench_model_times_both_planners_with_each_bundled_model(capsys, monkeypatch):
    import torch

    from tactile_studio.bench import model_speed

    monkeypatch.setattr("tactile_studio.tasks.TASK_NAMES", ("stick",))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)  # two intra-op threads on a busy 2-core machine are many times slower
        rows = model_speed.compare_planners("die", replans=1)
        assert main(["bench-model", "--planners", "--replans", "1", "--threads", "1"]) == 0
    finally:
        torch.set_num_threads(before)
    assert [r.controller for r in rows] == ["mpc", "mpc_plus"] and all(r.median_s > 0 and r.replans == 1 for r in rows)
    out = capsys.readouterr().out
    assert "stick  mpc_plus" in out and "stick: mpc_plus / mpc median replan time" in out
    assert main(["bench-model", "--planners", "--replans", "0"]) == 2


def test_a_percentile_over_runs_that_never_saw_the_goal_is_na_without_a_numpy_warning():
    """A run with no final distance (None: it ended out of contact) counts as infinitely far; a
    percentile that falls among them is n/a, and computing it prints no RuntimeWarning."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _percentile([0.5, None, None, None], 90) is None
        assert _percentile([0.5, 1.0, 2.0, None], 50) == 1.5
