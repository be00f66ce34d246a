"""``tactile-studio reproduce``: a tiny end-to-end run, resume after kill -9 and after Ctrl-C, and
the plan check, all on the real collect/train/bench code with the tiny predictor."""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from tactile_studio.bench.reproduce import Plan, plan_differences
from tactile_studio.cli import main
from tactile_studio.data.episodes import episode_indices
from tactile_studio.errors import ConfigError
from tests.support import wait_until

# 7400 * 0.0003 = 2 ball episodes; 20 training steps (the minimum); one trial of a few steps.
TINY = ["--task", "ball", "--fraction", "0.0003", "--train-config", "tiny", "--bench-episodes", "1",
        "--bench-steps", "3", "--workers", "1"]
ENV = {**os.environ, "MUJOCO_GL": "disable", "PYTHONUNBUFFERED": "1"}


def run_main(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def state_of(out: Path) -> dict:
    try:
        return json.loads((out / "reproduce.json").read_text())
    except (FileNotFoundError, ValueError):
        return {}


def stage_status(out: Path, key: str) -> str | None:
    return (state_of(out).get("stages", {}).get(key) or {}).get("status")


def episode_stats(out: Path) -> dict[str, tuple[int, int]]:
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in sorted((out / "ball/data/episodes").glob("*.npz"))}


def command(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "tactile_studio.cli", "reproduce", *TINY, "--out", str(out), *extra]


def start_until_training(out: Path) -> subprocess.Popen:
    """The command in a subprocess, returned once its train stage has started."""
    proc = subprocess.Popen(command(out, "--controllers", "centroid"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=ENV)
    try:
        wait_until(lambda: stage_status(out, "train ball") == "running" or proc.poll() is not None, 120,
                   "the train stage to start")
    except BaseException:
        proc.kill()
        raise
    return proc


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> tuple[Path, int, str]:
    out = tmp_path_factory.mktemp("repro") / "ball"
    code, stdout, err = run_main(["reproduce", *TINY, "--controllers", "centroid,mpc", "--out", str(out)])
    return out, code, stdout + err


def test_a_tiny_run_writes_the_report_with_table_1_and_the_wall_times(finished):
    out, code, output = finished
    assert code == 0, output
    report = (out / "report.md").read_text()
    assert "| tactile MPC |" in report and "| centroid baseline (paper: fixed step) |" in report
    assert "[fig_l2](ball/bench/fig_l2.png)" in report and (out / "ball/bench/fig_l2.png").is_file()
    assert "| ball | " in report and "| all | " in report and "reproduce --task ball" in report
    numbers = json.loads((out / "report.json").read_text())
    walls = numbers["wall_s"]["ball"]
    assert all(walls[s] > 0 for s in ("collect", "train", "bench"))
    assert walls["total"] == pytest.approx(walls["collect"] + walls["train"] + walls["bench"])
    assert set(numbers["table1"]["ball"]) == {"centroid", "mpc"} and numbers["versions"]["torch"]
    stages = state_of(out)["stages"]
    assert [k for k, v in stages.items() if v["status"] == "done"] == ["collect ball", "train ball", "bench ball",
                                                                         "report"]
    assert len(episode_indices(out / "ball/data")) == 2 and (out / "ball/model/eval.json").is_file()
    assert "[1/4] collect ball: done in" in output and "[2/4] train ball: done in" in output
    # Run again: every stage is skipped and the report printed again.
    code, again, _ = run_main(["reproduce", *TINY, "--controllers", "centroid,mpc", "--out", str(out)])
    assert code == 0 and again.count("done earlier") == 4 and "[3/4] bench ball: done earlier (" in again


def test_a_different_plan_on_the_same_out_is_refused_naming_the_field(finished):
    out, _, _ = finished
    before = (out / "reproduce.json").read_bytes()
    code, _, err = run_main(["reproduce", *TINY, "--controllers", "centroid,mpc", "--out", str(out),
                             "--bench-episodes", "2"])
    assert code == 2 and "--bench-episodes is 1 but this run asks for 2" in err
    code, _, err = run_main(["reproduce", *TINY, "--controllers", "centroid", "--out", str(out)])
    assert code == 2 and "--controllers is centroid,mpc but this run asks for centroid" in err
    assert (out / "reproduce.json").read_bytes() == before


def test_options_are_checked_before_anything_is_written(tmp_path):
    for bad, word in ((["--fraction", "0"], "--fraction"), (["--fraction", "2"], "--fraction"),
                      (["--controllers", "mpc,foo"], "--controllers"), (["--workers", "0"], "--workers")):
        code, _, err = run_main(["reproduce", *TINY, *bad, "--out", str(tmp_path / "x")])
        assert code == 2 and word in err and not (tmp_path / "x").exists()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    code, _, err = run_main(["reproduce", *TINY, "--out", str(tmp_path / "other")])
    assert code == 2 and "not a reproduce folder" in err


def test_plan_differences_put_the_options_first():
    a, b = Plan(fraction=0.1).to_json(), Plan(fraction=0.2).to_json()
    assert plan_differences(a, b) == ["its --fraction is 0.1 but this run asks for 0.2"]
    a["training"]["ball"]["steps"] = 999  # a changed default (a task's recipe) is named when the options agree
    (difference,) = plan_differences(a, Plan(fraction=0.1).to_json())
    assert difference.startswith("its training is ") and '"steps": 999' in difference
    assert Plan(fraction=0.1).training("ball") == {"config": "sharp", "steps": 250, "lr_decay_steps": 100}
    assert Plan(fraction=0.1, train_config="tiny").training("stick") == {"config": "tiny", "steps": 400,
                                                                          "lr_decay_steps": 150}
    with pytest.raises(ConfigError, match="--seed"):
        Plan(seed=-1)


def test_kill_9_during_training_then_the_same_command_skips_the_collected_data(tmp_path):
    out = tmp_path / "killed"
    proc = start_until_training(out)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    assert stage_status(out, "collect ball") == "done" and stage_status(out, "train ball") == "running"
    files = episode_stats(out)
    assert len(files) == 2
    done = subprocess.run(command(out, "--controllers", "centroid"), capture_output=True, text=True, env=ENV,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert "collect ball: done earlier (" in done.stdout and "), skipped" in done.stdout
    assert episode_stats(out) == files  # not one episode file rewritten
    stages = state_of(out)["stages"]
    assert stages["collect ball"]["attempts"] == 1 and stages["train ball"]["attempts"] == 2
    assert all(stages[k]["status"] == "done" for k in ("train ball", "bench ball", "report"))
    assert (out / "report.md").is_file() and "| centroid baseline" in (out / "report.md").read_text()


def test_ctrl_c_stops_with_130_and_the_same_command_resumes_training_from_its_checkpoint(tmp_path):
    out = tmp_path / "stopped"
    proc = start_until_training(out)
    shown: list[str] = []
    reader = threading.Thread(target=lambda: shown.extend(iter(lambda: proc.stdout.read(1), "")), daemon=True)
    reader.start()
    try:  # the bar's postfix shows a loss from step 10 of 20: a step was taken, so stopping writes a checkpoint
        wait_until(lambda: "loss " in "".join(shown) or proc.poll() is not None, 120, "the first training loss")
        proc.send_signal(signal.SIGINT)
        err = proc.stderr.read()
        proc.wait(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "resume with the same command: tactile-studio reproduce --task ball" in err
    assert stage_status(out, "train ball") == "stopped" and (out / "ball/model/model.pt").is_file()
    done = subprocess.run(command(out, "--controllers", "centroid"), capture_output=True, text=True, env=ENV,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert state_of(out)["stages"]["train ball"]["outcome"]["resumed"] is True
