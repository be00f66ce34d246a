"""The snapshot and bench-rig commands, run as a user would."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from tactile_studio.cli import main


@pytest.mark.parametrize("task", ["ball", "stick", "die"])
def test_snapshot_writes_a_tactile_png_that_differs_from_the_background(tmp_path, task, capsys):
    out = tmp_path / f"{task}.png"
    assert main(["snapshot", "--rig", f"sim:{task}", "--out", str(out)]) == 0
    image = cv2.imread(str(out))
    assert image.shape == (240, 320, 3)
    assert "force" in capsys.readouterr().out
    from tactile_studio.rig import open_rig

    with open_rig(f"sim:{task}") as rig:
        background = cv2.cvtColor(rig.sensor.background(), cv2.COLOR_RGB2BGR)
    changed = np.abs(image.astype(int) - background.astype(int)).max(axis=2) > 20
    assert changed.sum() > 300, "the imprint should stand out of the background"


def test_snapshot_model_image_and_moves(tmp_path):
    out = tmp_path / "ball48.png"
    assert main(["snapshot", "--rig", "sim:ball", "--model", "--move", "2,0,0", "--move", "0,1,0",
                 "--out", str(out)]) == 0
    assert cv2.imread(str(out)).shape == (48, 64, 3)


def test_snapshot_bad_input_is_a_clear_error(tmp_path, capsys):
    assert main(["snapshot", "--rig", "sim:ball", "--move", "2,0", "--out", str(tmp_path / "a.png")]) == 2
    assert "DX,DY,DZ" in capsys.readouterr().err
    assert main(["snapshot", "--rig", "sim:pebble", "--out", str(tmp_path / "a.png")]) == 2
    assert "sim:ball" in capsys.readouterr().err
    assert main(["snapshot", "--rig", "sim:ball", "--move", "0,0,99", "--out", str(tmp_path / "a.png")]) == 2
    assert "outside the travel limits" in capsys.readouterr().err


def test_bench_rig_prints_figures():
    done = subprocess.run([sys.executable, "-m", "tactile_studio.cli", "bench-rig", "--task", "ball", "--steps", "20"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    rows = {line.split()[1]: line.split() for line in done.stdout.splitlines() if line.startswith("ball")}
    assert set(rows) == {"bench", "ideal", "plate"}  # every level, side by side
    assert all(float(row[2]) > 0 for row in rows.values())
