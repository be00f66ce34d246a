"""``tactile-studio goals list|capture|show``, run as a user would, and the one PNG writer's crash safety."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tactile_studio import fileio, imageio
from tactile_studio.cli import main
from tactile_studio.control.goals import GoalStore
from tactile_studio.errors import RecordingError


def goal_files(folder, name):
    return {p.name: p.read_bytes() for p in folder.glob(f"{name}*")}


def test_capture_on_the_ball_then_list_shows_it_with_its_task_and_truth(tmp_path, capsys):
    goals = tmp_path / "goals"
    assert main(["goals", "capture", "--rig", "sim:ball", "--dir", str(goals), "--name", "pressed",
                 "--press", "0.8"]) == 0
    out = capsys.readouterr().out
    assert "pressed" in out and str(goals / "pressed.png") in out
    assert {p.name for p in goals.iterdir()} == {"pressed.png", "pressed_48x64.png", "pressed.json"}
    meta = json.loads((goals / "pressed.json").read_text())
    assert meta["task"] == "ball" and meta["rig"] == "sim:ball:bench" and meta["truth"]["force_n"] > 0
    assert meta["truth"]["centroid_mm"] is not None  # pressed into the ball: a contact

    assert main(["goals", "list", "--dir", str(goals)]) == 0
    line = next(row for row in capsys.readouterr().out.splitlines() if "pressed" in row)
    assert "ball" in line and "sim:ball:bench" in line and "ground truth: contact centre" in line
    assert main(["goals", "list", "--dir", str(goals), "--task", "stick"]) == 0
    out = capsys.readouterr().out
    assert "no stick goals" in out and "1 goal(s) of other tasks not shown" in out


def test_a_taken_name_is_refused_and_the_first_goal_stays_intact(tmp_path, capsys):
    goals = tmp_path / "goals"
    assert main(["goals", "capture", "--dir", str(goals), "--name", "g", "--press", "0.5"]) == 0
    before = goal_files(goals, "g")
    capsys.readouterr()
    assert main(["goals", "capture", "--dir", str(goals), "--name", "g", "--press", "1.5"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "'g' exists already" in err and "another name" in err
    assert goal_files(goals, "g") == before
    assert not [p for p in goals.iterdir() if p.name.startswith(".")]  # no temporary file either


def test_show_prints_the_metadata_and_out_writes_the_stored_image(tmp_path, capsys):
    goals = tmp_path / "goals"
    # 0.5 mm: a die face flat in the bench level's yielding gel takes 5.8 N/mm, and a press at the stage's feed
    # overshoots it: 0.6 mm meets the 6 N limit (3.5 N at rest)
    assert main(["goals", "capture", "--rig", "sim:die", "--dir", str(goals), "--name", "die-20", "--press", "0.5"]) == 0
    capsys.readouterr()
    out_png = tmp_path / "shown" / "die.png"
    assert main(["goals", "show", "die-20", "--dir", str(goals), "--out", str(out_png)]) == 0
    out = capsys.readouterr().out
    assert "die-20" in out and "sim:die:bench" in out and "die face" in out and f"wrote {out_png}" in out
    assert np.array_equal(imageio.read_image(out_png), GoalStore(goals).load("die-20"))

    assert main(["goals", "show", "no-such", "--dir", str(goals)]) == 2
    err = capsys.readouterr().err
    assert "no goal named 'no-such'" in err and "the goals there: die-20" in err
    assert main(["goals", "show", "die-20", "--dir", str(goals), "--out", str(tmp_path / "x.jpg")]) == 2
    assert ".png" in capsys.readouterr().err


def test_list_on_an_empty_or_missing_folder_says_there_are_none(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    for folder in (empty, tmp_path / "missing"):
        assert main(["goals", "list", "--dir", str(folder)]) == 0
        out = capsys.readouterr().out
        assert "no goals" in out and "tactile-studio goals capture" in out
    assert not (tmp_path / "missing").exists()  # listing creates nothing


def test_list_names_the_goal_files_it_skips(tmp_path, capsys):
    store = GoalStore(tmp_path)
    store.save(np.zeros((240, 320, 3), np.uint8), name="fine", rig="sim:stick")
    (tmp_path / "broken.json").write_text("[]")
    assert main(["goals", "list", "--dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "fine" in out and "stick" in out and "no ground truth" in out
    assert "skipped 1" in out and "broken.json: holds a list" in out


def test_a_position_outside_the_travel_box_is_refused_with_the_limits(tmp_path, capsys):
    goals = tmp_path / "goals"
    assert main(["goals", "capture", "--dir", str(goals), "--at", "20", "0", "8"]) == 2
    err = capsys.readouterr().err
    assert "x=20.000 mm is outside the travel limits" in err and "x -14 to 14" in err and "z 4.5 to 30" in err
    assert not list(goals.glob("*.json"))  # nothing saved
    # inside the box: captured there, through the guard
    assert main(["goals", "capture", "--dir", str(goals), "--name", "beside", "--at", "3", "-2", "8"]) == 0
    goal = GoalStore(goals).get("beside")
    assert goal.position_mm == pytest.approx((3.0, -2.0, 8.0), abs=0.05)
    assert main(["goals", "capture", "--dir", str(goals), "--press", "40"]) == 2
    assert "below the travel box" in capsys.readouterr().err


# -- the one PNG writer --------------------------------------------------------------------------
def rgb(seed=0, size=(24, 32)):
    return np.random.default_rng(seed).integers(0, 255, (*size, 3), dtype=np.uint8)


def test_write_png_round_trips_rgb(tmp_path):
    path = imageio.write_png(tmp_path / "sub" / "a.png", rgb())
    assert np.array_equal(imageio.read_image(path), rgb())
    assert imageio.encode_png(rgb()).startswith(b"\x89PNG")
    with pytest.raises(RecordingError, match="uint8"):
        imageio.encode_png(rgb().astype(np.float32))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        imageio.encode_png(rgb()[:, :, 0])


def _untouched(path, before):
    assert path.read_bytes() == before
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left


def test_write_png_leaves_an_existing_file_alone_when_it_fails(tmp_path, monkeypatch):
    path = imageio.write_png(tmp_path / "goal.png", rgb(1))
    before = path.read_bytes()
    with pytest.raises(RecordingError):  # a wrong image: refused before the disk is touched
        imageio.write_png(path, rgb(2).astype(np.int16))
    _untouched(path, before)
    monkeypatch.setattr(imageio.cv2, "imencode", lambda *a, **k: (False, None))
    with pytest.raises(RecordingError, match="could not encode"):
        imageio.write_png(path, rgb(2))
    _untouched(path, before)
    monkeypatch.undo()

    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fileio.os, "replace", boom)  # the rename fails
    with pytest.raises(OSError, match="No space"):
        imageio.write_png(path, rgb(2))
    _untouched(path, before)
    monkeypatch.undo()

    def interrupted(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(fileio.os, "fsync", interrupted)  # Ctrl-C while the new file is flushed
    with pytest.raises(KeyboardInterrupt):
        imageio.write_png(path, rgb(2))
    _untouched(path, before)
