"""The studio's logic without a browser: goal store, strips, job runner, state, host and port checks."""

from __future__ import annotations

import json
import socket
import threading
import time

import cv2
import numpy as np
import pytest

from tactile_studio.cli import STUDIO_PREFIX, build_parser, main
from tactile_studio.control.goals import GoalStore, decode_goal_image
from tactile_studio.errors import ConfigError, RecordingError, TactileStudioError
from tactile_studio.rig import open_rig
from tactile_studio.studio import job_defs
from tactile_studio.studio.app import PortBusyError, Studio, StudioConfig, check_port_free, host_warning
from tactile_studio.studio.goals import draw_gallery
from tactile_studio.studio.job_runner import Job, JobBusyError, JobRunner
from tactile_studio.studio.jobs import format_eta, status_line
from tactile_studio.studio.jog import format_position
from tactile_studio.studio.motion import HardwareBusyError, HardwareLock
from tactile_studio.studio.recordings import episode_strip, list_entries
from tactile_studio.studio.state import StudioState
from tactile_studio.studio.strips import as_rgb_uint8, film_strip, frames_grid, thinned

NATIVE = (240, 320)


def png_bytes(rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return data.tobytes()


def frame(seed=0, size=NATIVE) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (*size, 3), dtype=np.uint8)


# -- goal store --------------------------------------------------------------------------------
def test_goal_store_save_list_load(tmp_path):
    store = GoalStore(tmp_path / "goals")
    goal = store.save(frame(), position_mm=(1.0, -2.0, 6.5), rig="sim:ball")
    assert goal.name == "goal-001"
    assert {p.name for p in store.folder.iterdir()} == {"goal-001.png", "goal-001_48x64.png", "goal-001.json"}
    meta = json.loads((store.folder / "goal-001.json").read_text())
    assert meta["name"] == "goal-001" and meta["position_mm"] == [1.0, -2.0, 6.5] and meta["rig"] == "sim:ball"
    assert "T" in meta["time"]  # ISO 8601
    assert np.array_equal(store.load("goal-001"), frame())
    assert store.load("goal-001", model=True).shape == (48, 64, 3)
    assert store.save(frame(1)).name == "goal-002"
    assert [g.name for g in store.list()] == ["goal-001", "goal-002"]
    with pytest.raises(RecordingError, match="exists"):
        store.save(frame(), name="goal-001")
    with pytest.raises(RecordingError, match="goal name"):
        store.save(frame(), name="../evil")


def test_goal_store_rename_and_delete(tmp_path):
    store = GoalStore(tmp_path)
    store.save(frame(), name="a")
    store.save(frame(1), name="b")
    renamed = store.rename("a", "ball-left")
    assert renamed.name == "ball-left"
    assert not (tmp_path / "a.png").exists() and (tmp_path / "ball-left_48x64.png").exists()
    assert json.loads((tmp_path / "ball-left.json").read_text())["name"] == "ball-left"
    with pytest.raises(RecordingError, match="exists"):
        store.rename("ball-left", "b")
    store.delete("b")
    assert [g.name for g in store.list()] == ["ball-left"]
    assert not list(tmp_path.glob("b.*")) and not list(tmp_path.glob("b_*"))
    with pytest.raises(RecordingError, match="no goal"):
        store.delete("b")
    assert draw_gallery(store, "ball-left").dtype == np.uint8


def test_delete_moves_a_goal_to_the_trash_and_undo_brings_it_back_whole(tmp_path):
    store = GoalStore(tmp_path)
    store.save(frame(), name="a")
    before = {p.name: p.read_bytes() for p in tmp_path.glob("a*")}
    entry = store.delete("a")
    assert store.list() == [] and not list(tmp_path.glob("a*"))  # gone from the goals...
    assert store.trashed() == [entry] and entry.endswith("-a")
    assert {p.name for p in (store.trash / entry).iterdir()} == set(before)  # ...into the trash, every file
    assert store.restore(entry).name == "a"
    assert {p.name: p.read_bytes() for p in tmp_path.glob("a*")} == before  # byte for byte
    assert store.trashed() == []
    # a goal of that name made meanwhile: the restore is refused and the deleted one stays in the trash
    entry = store.delete("a")
    store.save(frame(1), name="a")
    with pytest.raises(RecordingError, match="exists again"):
        store.restore(entry)
    assert store.trashed() == [entry] and len(list((store.trash / entry).iterdir())) == 3
    for bad in ("../a", "x", f"{entry}/../.."):
        with pytest.raises(RecordingError, match="nothing to restore"):
            store.restore(bad)


def test_the_goals_panel_deletes_to_the_trash_with_undo(tmp_path):
    ws = tmp_path / "ws"
    GoalStore(ws / "goals").save(frame(), name="x")
    with Studio(StudioConfig(port=0, workspace=ws)) as studio:
        panel = studio.panels["goals"]
        assert not panel.undo.visible
        panel._delete()
        assert studio.state.active_goal is None and panel.undo.visible and panel.undo.label == "Undo delete of x"
        panel._undo_delete()
        assert studio.state.active_goal == "x" and not panel.undo.visible
        assert panel.active.options == ("x",)


def test_upload_validation(tmp_path):
    with pytest.raises(RecordingError, match="not an image"):
        decode_goal_image(b"hello, I am a text file", "notes.txt", NATIVE)
    with pytest.raises(RecordingError, match="cannot be decoded"):
        decode_goal_image(b"\x89PNG\r\n\x1a\n" + b"\x00garbage" * 20, "broken.png", NATIVE)
    with pytest.raises(RecordingError, match="empty"):
        decode_goal_image(b"", "empty.png", NATIVE)
    same, warnings = decode_goal_image(png_bytes(frame()), "ok.png", NATIVE)
    assert same.shape == (*NATIVE, 3) and warnings == []
    for h, w in ((8, 8), (47, 64), (48, 63)):  # below the model's 64x48 image: refused, with its size
        with pytest.raises(RecordingError, match=f"is {w}x{h} px; a goal image must be at least 64x48 px"):
            decode_goal_image(png_bytes(frame(size=(h, w))), "tiny.png", NATIVE)
    resized, warnings = decode_goal_image(png_bytes(frame(size=(48, 64))), "small.png", NATIVE)
    assert resized.shape == (*NATIVE, 3)
    assert len(warnings) == 1 and "64x48" in warnings[0] and "resized" in warnings[0]
    goal, warnings = GoalStore(tmp_path).save_upload(png_bytes(frame(size=(480, 640))), "my goal.png", NATIVE)
    assert goal.name == "my-goal" and goal.source == "upload" and goal.position_mm is None and warnings


# -- strips ------------------------------------------------------------------------------------
def test_film_strip_and_grid():
    goal, current = frame(0), frame(1, size=(48, 64))
    predicted = [np.random.default_rng(i).random((3, 48, 64)).astype(np.float32) for i in range(4)]
    strip = film_strip(goal, current, predicted, scale=2, labels=True)
    assert strip.dtype == np.uint8 and strip.ndim == 3 and strip.shape[2] == 3
    assert strip.shape[0] == 48 * 2 + 14  # one row of tiles under a label bar
    assert strip.shape[1] > 6 * 64 * 2
    assert film_strip(None, current, scale=1, labels=False).shape == (48, 2 * 64 + 4, 3)
    grid = frames_grid(np.zeros((10, 48, 64, 3), np.uint8), scale=1, cols=4, labels=False, gap_px=2)
    assert grid.shape == (3 * 48 + 2 * 2, 4 * 64 + 3 * 2, 3)
    assert as_rgb_uint8(np.ones((3, 4, 5))).shape == (4, 5, 3)
    assert as_rgb_uint8(np.ones((4, 5, 3))).max() == 255


def test_a_plan_is_thinned_to_at_most_n_frames_keeping_the_last():
    plan = [f"t+{k}" for k in range(1, 16)]
    assert thinned(plan, 3) == (["t+5", "t+10", "t+15"], [5, 10, 15])
    assert thinned(plan[:7], 3) == (["t+3", "t+6", "t+7"], [3, 6, 7])  # the last frame is always shown
    assert thinned(plan[:2], 6) == (["t+1", "t+2"], [1, 2])
    assert thinned([], 3) == ([], [])


# -- job runner ------------------------------------------------------------------------------------
def test_job_runner_done_failed_and_busy():
    runner = JobRunner()
    seen = []
    runner.subscribe(lambda s: seen.append(s.state))
    release = threading.Event()

    def slow(progress, cancel):
        progress({"fraction": 0.5, "text": "half", "eta_s": 3.0})
        release.wait(5)
        return 42

    runner.submit(Job("slow", slow))
    with pytest.raises(JobBusyError):
        runner.submit(Job("other", lambda p, c: None))
    release.set()
    status = runner.wait(5)
    assert status.state == "done" and status.result == 42 and status.progress["text"] == "half"
    assert seen[0] == "running" and seen[-1] == "done"

    def broken(progress, cancel):
        raise ValueError("the dataset is empty")

    runner.submit(Job("broken", broken))
    status = runner.wait(5)
    assert status.state == "failed" and "ValueError: the dataset is empty" in status.error
    assert "failed" in status_line(status) and "the dataset is empty" in status_line(status)


def test_job_runner_cancel():
    runner = JobRunner()
    started = threading.Event()

    def loop(progress, cancel):
        started.set()
        while not cancel.is_set():
            time.sleep(0.01)
        return "stopped"

    runner.submit(Job("loop", loop))
    started.wait(5)
    assert runner.cancel()
    assert runner.status.state in ("cancelling", "cancelled")
    assert runner.wait(5).state == "cancelled"
    assert not runner.cancel()  # nothing left to cancel


def test_hardware_jobs_hold_the_hardware_lock():
    lock = HardwareLock()
    runner = JobRunner(lock, hardware_timeout_s=0.1)
    owner_seen = []
    runner.submit(Job("drive", lambda p, c: owner_seen.append(lock.owner), uses_hardware=True))
    runner.wait(5)
    assert owner_seen == ["drive"] and lock.owner is None
    with lock.hold("jog"):
        with pytest.raises(HardwareBusyError, match="jog"):
            runner.submit(Job("drive", lambda p, c: None, uses_hardware=True))
        with pytest.raises(HardwareBusyError, match="jog"):
            with lock.hold("another"):
                pass
    assert runner.status.state == "done"


def test_collect_job_writes_a_dataset_the_review_panel_reads(tmp_path):
    runner = JobRunner()
    updates = []
    runner.subscribe(lambda s: updates.append(dict(s.progress)))
    runner.submit(job_defs.make_collect_job("sim:ball", tmp_path / "datasets" / "one", 1))
    status = runner.wait(60)
    assert status.state == "done", status.error
    assert status.result["episodes"] == 1
    assert updates[-1]["fraction"] == 1.0 and "1/1 episodes" in updates[-1]["text"]
    entries = list_entries(tmp_path / "datasets", tmp_path / "runs")
    assert [e.label for e in entries] == ["dataset: one"]
    strip, caption = episode_strip(entries[0].path, 0)
    assert strip.dtype == np.uint8 and "episode 0" in caption


# -- MPC and the centroid baseline on the studio's rig ------------------------------------------------
@pytest.fixture
def pressed_rig(tmp_path):
    """sim:ball pressed into the ball, and a goal captured there (as the Goals tab does)."""
    from tactile_studio.control.episode import RigSession, RunConfig

    rig = open_rig("sim:ball")
    RigSession(rig, RunConfig()).start(np.random.default_rng(3))
    goal = GoalStore(tmp_path / "goals").save(rig.sensor.read(), position_mm=rig.stage.position_mm, rig=rig.spec)
    yield rig, tmp_path / "goals" / f"{goal.name}.png"
    rig.close()


def _run_job(job, lock=None, on_progress=None):
    runner = JobRunner(lock)
    reports = []

    def listen(status):
        if status.running and status.progress and (not reports or reports[-1] is not status.progress):
            reports.append(status.progress)
            if on_progress is not None:
                on_progress(status.progress)

    runner.subscribe(listen)
    runner.submit(job)
    return runner.wait(60), reports


def test_mpc_job_runs_on_the_rig_and_writes_a_run_review_reads(pressed_rig, tmp_path):
    from tactile_studio.control.records import read_run
    from tactile_studio.studio.recordings import run_view

    rig, goal_path = pressed_rig
    lock = HardwareLock()
    job = job_defs.make_mpc_job(rig, goal_path, None, steps=2, cem_samples=10, cem_iters=1,
                                run_dir=tmp_path / "runs" / "mpc-1", seed=0)
    assert job.uses_hardware and job.kind == "mpc" and "ball" in job.name
    owners = []
    status, reports = _run_job(job, lock, on_progress=lambda p: owners.append(lock.owner))
    assert status.state == "done", status.error
    assert set(owners) == {job.name} and lock.owner is None  # jogs were refused while it ran
    steps = [r for r in reports if r.get("text", "").startswith("step ")]
    assert len(steps) == 2 and all(r["strip"].dtype == np.uint8 for r in steps)
    # step 0 sends the zero action (no plan); step 1 shows goal | now | difference, the plan's frames below,
    # then the real frames: one row more, in rows of three readable tiles
    assert steps[1]["strip"].shape[0] > steps[0]["strip"].shape[0]
    assert steps[1]["strip"].shape[1] == steps[0]["strip"].shape[1] < 3 * 64 * 4 + 40
    assert status.result["run"].endswith("mpc-1") and status.result["steps"] == 2
    record = read_run(tmp_path / "runs" / "mpc-1")
    assert record.controller == "mpc" and record.steps == 2 and not record.info["cancelled"]
    assert record.arrays["predictions"].shape[1] == 15 and record.info["seed"] == 0  # H = 15 (ball)
    assert [e.label for e in list_entries(tmp_path / "datasets", tmp_path / "runs")] == ["run: mpc-1"]
    image, text = run_view(tmp_path / "runs" / "mpc-1")
    assert image.dtype == np.uint8 and "final image MSE" in text and "step 1" in text
    # a second run started within the same second does not collide with the first
    again = job_defs.make_mpc_job(rig, goal_path, "bundled", steps=1, cem_samples=10, cem_iters=1,
                                  run_dir=tmp_path / "runs" / "mpc-1", seed=1)
    assert _run_job(again)[0].result["run"].endswith("mpc-1-2")


def test_centroid_job_and_stop_between_steps(pressed_rig, tmp_path):
    from tactile_studio.control.records import read_run

    rig, goal_path = pressed_rig
    job = job_defs.make_centroid_job(rig, goal_path, steps=2, run_dir=tmp_path / "runs" / "c-1", seed=0)
    assert job.uses_hardware and job.kind == "centroid"
    status, reports = _run_job(job)
    assert status.state == "done", status.error
    assert read_run(tmp_path / "runs" / "c-1").controller == "centroid"
    assert reports[-1]["plot"]["x"] == [0, 1] and "wrote runs/c-1" in reports[-1]["text"]

    # STOP after the first step: the stage halts and locks, the run ends cancelled and is kept
    state = StudioState(rig, tmp_path / "ws")
    runner = JobRunner(state.hardware)
    state.cancel_jobs = runner.cancel
    try:
        stopped = []

        def stop_once(status):
            if status.running and status.progress.get("text", "").startswith("step 1/") and not stopped:
                stopped.append(True)
                state.emergency_stop()

        runner.subscribe(stop_once)
        runner.submit(job_defs.make_centroid_job(rig, goal_path, steps=50, run_dir=tmp_path / "runs" / "c-2", seed=0))
        status = runner.wait(60)
        assert status.state == "cancelled" and rig.stage.state == "locked", status.error
        record = read_run(tmp_path / "runs" / "c-2")
        assert record.info["cancelled"] and record.steps <= 2
        with pytest.raises(TactileStudioError, match="Unlock"):  # no run starts on a stopped stage
            job_defs.make_centroid_job(rig, goal_path, steps=2, run_dir=tmp_path / "runs" / "c-3")
    finally:
        state.close()


def test_stop_during_mpc_keeps_a_cancelled_run(pressed_rig, tmp_path):
    """STOP mid-run: every kind of move the run makes (the contact guard's watched moves too) ends quietly."""
    from tactile_studio.control.records import read_run

    rig, goal_path = pressed_rig
    rig.world.config.realtime = True  # as in the studio: moves take real time, so STOP can land in one
    state = StudioState(rig, tmp_path / "ws")
    runner = JobRunner(state.hardware)
    state.cancel_jobs = runner.cancel
    try:
        def stop_mid_move():  # as the STOP button does, from another thread, while the stage moves
            deadline = time.monotonic() + 30
            while rig.stage.state != "moving" and time.monotonic() < deadline:
                time.sleep(0.001)
            state.emergency_stop()

        def stop_at_step_3(status):
            if status.running and status.progress.get("text", "").startswith("step 3/"):
                threading.Thread(target=stop_mid_move, daemon=True).start()

        runner.subscribe(stop_at_step_3)
        runner.submit(job_defs.make_mpc_job(rig, goal_path, None, steps=100, cem_samples=10, cem_iters=1,
                                            run_dir=tmp_path / "runs" / "m-1", seed=0))
        status = runner.wait(60)
        assert status.state == "cancelled" and status.error is None, status.error
        record = read_run(tmp_path / "runs" / "m-1")
        assert record.info["cancelled"] and record.steps < 100 and rig.stage.state == "locked"
    finally:
        state._rig = None  # the fixture closes the rig
        state.close()


def test_mpc_model_choices(tmp_path):
    assert job_defs.model_choices(tmp_path / "none") == ["bundled"]
    (tmp_path / "trained").mkdir()
    (tmp_path / "trained" / "model.pt").write_bytes(b"")
    (tmp_path / "empty").mkdir()
    assert job_defs.model_choices(tmp_path) == ["bundled", "trained"]
    assert job_defs.resolve_mpc_model(None, "ball") == "ball" == job_defs.resolve_mpc_model("bundled", "ball")
    assert job_defs.resolve_mpc_model(tmp_path / "trained", "ball") == tmp_path / "trained"
    with pytest.raises(ConfigError, match="train one"):
        job_defs.resolve_mpc_model(tmp_path / "empty", "ball")
    with pytest.raises(ConfigError, match="no bundled model"):
        job_defs.resolve_mpc_model(None, "cube")


def test_training_job_trains_and_reports_a_loss_curve(tmp_path):
    import threading

    from tactile_studio.data.collect import CollectConfig, collect

    collect("sim:ball", tmp_path / "data", CollectConfig(episodes=3, seed=0))
    job = job_defs.make_train_job(tmp_path / "data", tmp_path / "model", steps=4, config="tiny")
    assert not job.uses_hardware
    reports = []
    result = job.run(reports.append, threading.Event())
    assert (tmp_path / "model" / "model.pt").exists() and result["steps"] == 4
    assert (tmp_path / "model" / "strip.png").exists() and (tmp_path / "model" / "eval.json").exists()
    assert reports[-1]["fraction"] == 1.0 and reports[-1]["curves"]["series"][1]["x"]


def test_formatting():
    assert format_eta(None) == "ETA --" and format_eta(4.4) == "ETA 4 s" and format_eta(75) == "ETA 1:15"
    assert "-0.000" not in format_position(np.array([-1e-5, 0.0, 8.5]), "idle")
    assert "LOCKED" in format_position(np.zeros(3), "locked")


# -- state: motion worker, STOP, lending the hardware ------------------------------------------------
def test_state_motion_stop_and_lend(tmp_path):
    rig = open_rig("sim:ball")
    notes = []
    state = StudioState(rig, tmp_path)
    state.set_notify_sink(lambda title, body, level: notes.append((title, level)))
    try:
        x0 = state.rig.stage.position_mm[0]
        state.post_move_by((1.0, 0.0, 0.0))
        state._moves.join()
        assert state.rig.stage.position_mm[0] == pytest.approx(x0 + 1.0, abs=0.05)
        state.emergency_stop()
        assert state.rig.stage.state == "locked"
        state.post_move_by((1.0, 0.0, 0.0))
        state._moves.join()
        assert state.rig.stage.position_mm[0] == pytest.approx(x0 + 1.0, abs=0.05)
        assert ("Locked", "warning") in notes  # the refused move says why (locked: press Unlock)
        state.post_unlock()
        state._moves.join()
        assert state.rig.stage.state == "idle"
        with state.lend_rig():
            assert state.rig is None and state.sample().stage_state == "lent" and state.read_frame() is None
            state.emergency_stop()  # STOP while a job has the hardware: the reopened stage comes back locked
        assert state.rig is not None and state.rig.stage.state == "locked"
        assert state.sample(with_truth=True).object_pos_mm is not None
    finally:
        state.close()


@pytest.mark.parametrize("task", ["ball", "die"])
def test_manual_jogs_down_stop_at_the_force_limit(tmp_path, task):
    rig = open_rig(f"sim:{task}")
    notes = []
    state = StudioState(rig, tmp_path)
    state.set_notify_sink(lambda title, body, level: notes.append((title, body, level)))
    try:
        forces = []
        for _ in range(12):  # 12 mm of -Z from the start pose: far past contact and the gel's travel
            state.post_move_by((0.0, 0.0, -1.0))
            state._moves.join()
            forces.append(rig.force_n())
        assert max(forces) <= 6.0 + 1e-3, forces
        assert max(forces) > 3.0, "the jogs did press into the object"
        assert any(title == "Stage" and "contact guard" in body for title, body, _ in notes), notes
        state.post_move_by((0.0, 0.0, 2.0))  # backing off is never blocked
        state._moves.join()
        assert rig.force_n() < max(forces)
    finally:
        state.close()


def test_manual_jogs_lift_off_the_stick_move_and_press_again(tmp_path):
    rig = open_rig("sim:stick")
    state = StudioState(rig, tmp_path)
    try:
        def jog(dx, dy, dz):
            state.post_move_by((dx, dy, dz))
            state._moves.join()
            return rig.force_n(), rig.ground_truth()

        force = 0.0
        while force < 0.5:  # down onto the cap in 0.2 mm taps
            force, _ = jog(0.0, 0.0, -0.2)
        force, _ = jog(2.0, 0.0, 0.0)  # drag: the stick leans
        assert 0.05 < force <= 6.0
        force, truth = jog(0.0, 0.0, 3.0)  # lift: off the cap, no imprint, its springs centre it
        assert force < 0.02 and truth.contact_centroid_mm is None
        assert np.linalg.norm(truth.stick_deflection_deg) < 1.0
        jog(-4.0, 0.0, 0.0)
        forces = [jog(0.0, 0.0, -1.0)[0] for _ in range(5)]  # press again, 5 mm down: the guard holds
        assert max(forces) <= 6.0 + 1e-3 and forces[-1] > 0.05, forces
    finally:
        state.close()


# -- host and port ------------------------------------------------------------------------------------
def test_host_warning():
    assert host_warning("127.0.0.1") is None and host_warning("localhost") is None and host_warning("::1") is None
    assert "every network interface" in host_warning("0.0.0.0")
    assert "WARNING" in host_warning("192.168.1.20")


@pytest.fixture
def busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        yield s.getsockname()[1]


def test_busy_port_is_a_clear_error(busy_port, capsys):
    with pytest.raises(PortBusyError, match=f"port {busy_port} .* already in use"):
        check_port_free("127.0.0.1", busy_port)
    with pytest.raises(PortBusyError):
        Studio(StudioConfig(port=busy_port)).start()
    assert main(["--port", str(busy_port)]) == 2
    assert "already in use" in capsys.readouterr().err


def test_cli_bare_command_is_the_studio():
    args = build_parser().parse_args(["--port", "9000", "--rig", "sim:die", "--host", "0.0.0.0"])
    assert args.command is None
    assert getattr(args, f"{STUDIO_PREFIX}port") == 9000 and getattr(args, f"{STUDIO_PREFIX}rig") == "sim:die"
    args = build_parser().parse_args(["studio", "--port", "9001"])
    assert args.command == "studio" and args.port == 9001
    args = build_parser().parse_args(["stage", "--rig", "sim:stick", "status"])
    assert args.rig == "sim:stick"


def test_bare_command_serves_until_ctrl_c(tmp_path):
    import signal
    import subprocess
    import sys
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "tactile_studio.cli", "--port", str(port), "--workspace",
                             str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if "open http://" in line:
                break
        assert f"http://127.0.0.1:{port}" in "".join(lines), "".join(lines)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as response:
            assert response.status == 200 and b"<html" in response.read(2000).lower()
        assert (tmp_path / "goals").is_dir() and (tmp_path / "datasets").is_dir()
        import threading

        # Keep reading the child's output, so that a full pipe can never block its shutdown.
        drain = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
        drain.start()
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise AssertionError("the studio did not stop within 60 s of Ctrl-C:\n" + "".join(lines)) from None
        assert code == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()


# -- issue 11: bad workspace files, goal paths, faults, goal images ---------------------------------
def _png_header_only(width: int, height: int, color_type: int = 2) -> bytes:
    """A PNG whose IHDR claims ``width`` x ``height`` with a body of a few bytes (decoding would allocate it all)."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, color_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")


def _write_run_dir(root, *, arrays: bool = True) -> None:
    root.mkdir(parents=True)
    (root / "run.json").write_text(json.dumps({"controller": "mpc", "rig": "sim:ball", "metrics": {}, "info": {}}))
    for name, size in (("goal.png", NATIVE), ("goal_model.png", (48, 64))):
        cv2.imwrite(str(root / name), frame(size=size))
    if arrays:
        np.savez(root / "arrays.npz", frames=np.zeros((3, 48, 64, 3), np.uint8))


def _bad_run_json(ws):
    _write_run_dir(ws / "runs" / "r1")
    (ws / "runs" / "r1" / "run.json").write_text("[]")
    return "runs/r1/run.json"


def _truncated_arrays(ws):
    _write_run_dir(ws / "runs" / "r2")
    data = (ws / "runs" / "r2" / "arrays.npz").read_bytes()
    (ws / "runs" / "r2" / "arrays.npz").write_bytes(data[: len(data) // 2])
    return "runs/r2/arrays.npz"


def _corrupt_member(ws):
    """A run that passes the cheap scan (the zip directory is intact) but fails when it is opened."""
    _write_run_dir(ws / "runs" / "r3")
    path = ws / "runs" / "r3" / "arrays.npz"
    data = bytearray(path.read_bytes())
    data[200:400] = b"\xff" * 200  # inside frames.npy: a CRC error when read
    path.write_bytes(bytes(data))
    return "runs/r3"


def _eval_json_list(ws):
    (ws / "models" / "m").mkdir(parents=True)
    (ws / "models" / "m" / "model.pt").write_bytes(b"")
    (ws / "models" / "m" / "eval.json").write_text("[1, 2]")
    return "models/m/eval.json"


def _meta_json_list(ws):
    (ws / "datasets" / "d").mkdir(parents=True)
    (ws / "datasets" / "d" / "meta.json").write_text("[]")
    return "datasets/d/meta.json"


def _goal_sidecar_list(ws):
    (ws / "goals").mkdir(parents=True)
    cv2.imwrite(str(ws / "goals" / "g.png"), frame())
    (ws / "goals" / "g.json").write_text("[]")
    return "goals/g.json"


@pytest.mark.parametrize("make_bad", [_bad_run_json, _truncated_arrays, _corrupt_member, _eval_json_list,
                                      _meta_json_list, _goal_sidecar_list])
def test_studio_starts_with_a_bad_workspace_file_and_names_it(tmp_path, make_bad, caplog):
    ws = tmp_path / "ws"
    named = make_bad(ws)
    with caplog.at_level("WARNING"), Studio(StudioConfig(port=0, workspace=ws)) as studio:
        review, goals = studio.panels["review"], studio.panels["goals"]
        shown = review.skipped_md.content + "\n" + goals.summary.content
        assert named in shown, shown
        assert "Skipped" in shown
        assert named in caplog.text  # the terminal says so too
        assert studio.state.rig is not None  # and the studio works
    if make_bad is _eval_json_list:  # the model stays listed (its strip may be fine); its report says why
        from tactile_studio.studio.recordings import model_view

        assert "eval.json skipped: holds a list" in model_view(ws / "models" / "m")[1]


def test_review_lists_only_readable_runs(tmp_path):
    from tactile_studio.studio.workspace import scan_runs

    _write_run_dir(tmp_path / "runs" / "good")
    _bad_run_json(tmp_path)
    _truncated_arrays(tmp_path)
    _write_run_dir(tmp_path / "runs" / "no-goal")
    (tmp_path / "runs" / "no-goal" / "goal.png").unlink()
    skipped = []
    entries = list_entries(tmp_path / "datasets", tmp_path / "runs", tmp_path / "models", skipped=skipped)
    assert [e.label for e in entries] == ["run: good"]
    reasons = {s.describe(tmp_path): s for s in skipped}
    assert any(k.startswith("runs/r1/run.json: holds a list") for k in reasons), reasons
    assert any(k.startswith("runs/r2/arrays.npz: truncated") for k in reasons), reasons
    assert any(k.startswith("runs/no-goal/goal.png: missing") for k in reasons), reasons
    assert [p.name for p in scan_runs(tmp_path / "runs")[0]] == ["good"]


def test_goal_identity_is_its_file_stem_and_delete_stays_in_goals(tmp_path):
    ws = tmp_path / "ws"
    store = GoalStore(ws / "goals")
    store.save(frame(), name="x")
    sidecar = ws / "goals" / "x.json"
    sidecar.write_text(json.dumps({**json.loads(sidecar.read_text()), "name": "../victim"}))
    victims = [ws / "victim.png", ws / "victim.json", ws / "victim_48x64.png"]
    for v in victims:
        v.write_bytes(b"not yours")
    (ws / "goals" / "y.json").write_text(json.dumps({"name": "../victim"}))  # no y.png: not a goal
    goals, skipped = store.scan()
    assert [g.name for g in goals] == ["x"]
    assert [s.describe(ws) for s in skipped] == ["goals/y.json: its image y.png is missing"]
    for bad in ("../victim", "/tmp/victim", "..", "x/../../victim"):
        for action in (store.delete, store.load, lambda n: store.rename(n, "z"), lambda n: store.rename("x", n)):
            with pytest.raises(RecordingError, match="goal name"):
                action(bad)
    # the Goals panel deletes the goal it lists: goals/x.*, and nothing outside goals/
    with Studio(StudioConfig(port=0, workspace=ws)) as studio:
        panel = studio.panels["goals"]
        assert studio.state.active_goal == "x" and panel.active.options == ("x",)
        panel._delete()
        assert studio.state.active_goal is None
    assert not list((ws / "goals").glob("x*"))
    assert all(v.read_bytes() == b"not yours" for v in victims)


def test_goal_images_are_validated_before_decoding(tmp_path, monkeypatch):
    store = GoalStore(tmp_path / "goals")
    gray = cv2.imencode(".png", frame()[:, :, 0])[1].tobytes()
    with pytest.raises(RecordingError, match="grayscale"):
        decode_goal_image(gray, "gray.png", NATIVE)
    rgba = np.dstack([frame(), np.zeros(NATIVE, np.uint8)])
    with pytest.raises(RecordingError, match="fully transparent"):
        store.save_upload(cv2.imencode(".png", rgba)[1].tobytes(), "clear.png", NATIVE)
    rgba[..., 3] = 255
    rgba[:10, :10, 3] = 128
    with pytest.raises(RecordingError, match="100 transparent or partly transparent pixels"):
        decode_goal_image(cv2.imencode(".png", rgba)[1].tobytes(), "patchy.png", NATIVE)
    rgba[..., 3] = 255  # opaque: the alpha channel is dropped
    opaque, _ = decode_goal_image(cv2.imencode(".png", rgba)[1].tobytes(), "opaque.png", NATIVE)
    assert np.array_equal(opaque, cv2.cvtColor(rgba[..., :3], cv2.COLOR_BGR2RGB))
    # a 20000x20000 PNG of a few hundred bytes is refused from its header: nothing is decoded
    import tactile_studio.imageio as imageio

    monkeypatch.setattr(imageio.cv2, "imdecode", lambda *a: pytest.fail("decoded before the size check"))
    with pytest.raises(RecordingError, match="20000x20000"):
        store.save_upload(_png_header_only(20000, 20000), "huge.png", NATIVE)
    assert not list(store.folder.iterdir())  # nothing was saved by any refused upload
    # a goal file on disk that is refused shows as an empty tile, not a crash
    monkeypatch.undo()
    store.save(frame(), name="ok")
    (store.folder / "ok_48x64.png").write_bytes(_png_header_only(20000, 20000))
    assert draw_gallery(store, "ok").dtype == np.uint8
    with pytest.raises(RecordingError, match="20000x20000"):
        store.load("ok", model=True)


FAST_GRBL = 'boot_wait_s = 0.0\npoll_interval_s = 0.02\nfeed_mm_min = 6000.0\nconnect_timeout_s = 2.0\n'


@pytest.fixture
def grbl_state(tmp_path):
    """The studio's state on a fake GRBL board and a recorded sensor; (state, device, notes)."""
    from tests.fakes import make_video
    from tests.fakes.grbl_device import FakeGrbl

    with FakeGrbl(tmp_path / "ttyGRBL") as device:
        video = make_video(tmp_path / "gel.avi")
        toml = tmp_path / "rig.toml"
        toml.write_text(f'[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_GRBL}'
                        f'[sensor]\nkind = "camera"\ndevice = "{video}"\n')
        state = StudioState(open_rig(str(toml)), tmp_path / "ws")
        notes = []
        state.set_notify_sink(lambda title, body, level: notes.append((title, body, level)))
        try:
            yield state, device, notes
        finally:
            state.close()


def _command(state, post) -> None:
    post()
    state._moves.join()


def test_port_lost_while_the_devices_are_lent_ends_in_fault_and_unlock_reconnects(grbl_state):
    from tactile_studio.errors import DeviceNotConnectedError

    state, device, notes = grbl_state
    runner = JobRunner(state.hardware, hardware_timeout_s=1.0)

    def collect_on_hardware(progress, cancel):  # as the collect job does: borrow the devices
        with state.lend_rig():
            device.unplug()  # the USB cable is pulled while the job has the machine
            raise DeviceNotConnectedError("the GRBL port was lost")

    runner.submit(Job("collect", collect_on_hardware, uses_hardware=True))
    status = runner.wait(30)
    assert status.state == "failed" and "port was lost" in status.error  # the job's own error is reported
    assert state.hardware.owner is None  # the hardware is handed back
    assert state.rig is None and state.sample().stage_state == "fault"
    assert notes[-1][0] == "Rig disconnected" and "Unlock" in notes[-1][1]
    _command(state, lambda: state.post_move_by((-1.0, 0.0, 0.0)))  # a jog says what is wrong, not "wait"
    assert "disconnected" in notes[-1][1] and "Unlock" in notes[-1][1]
    _command(state, state.post_unlock)  # still unplugged: Unlock tries again, and says so
    assert state.sample().stage_state == "fault" and notes[-1][0] == "Rig disconnected"
    device.replug()
    _command(state, state.post_unlock)
    assert notes[-1][0] == "Reconnected" and state.sample().stage_state == "idle"
    _command(state, lambda: state.post_move_by((-1.0, 0.0, 0.0)))
    assert state.rig.stage.position_mm[0] == pytest.approx(-1.0, abs=1e-3)


def test_port_lost_while_a_job_drives_the_studios_rig_ends_in_fault_and_unlock_reconnects(grbl_state):
    state, device, notes = grbl_state
    runner = JobRunner(state.hardware, hardware_timeout_s=1.0)

    def drive(progress, cancel):  # as an MPC run does: move the studio's own rig
        device.unplug()
        state.rig.stage.move_by(-1.0, 0.0, 0.0)

    runner.submit(Job("mpc", drive, uses_hardware=True))
    status = runner.wait(30)
    assert status.state == "failed" and state.hardware.owner is None
    wait_s = time.monotonic() + 5
    while state.sample().stage_state != "fault" and time.monotonic() < wait_s:
        time.sleep(0.02)
    assert state.sample().stage_state == "fault"
    _command(state, state.post_unlock)  # the stage cannot reconnect by itself: the rig is reopened, and fails
    assert state.sample().stage_state == "fault" and notes[-1][0] == "Rig disconnected"
    device.replug()
    _command(state, state.post_unlock)
    assert notes[-1][0] == "Reconnected" and state.sample().stage_state == "idle"
    _command(state, lambda: state.post_move_by((-1.0, 0.0, 0.0)))
    assert state.rig.stage.position_mm[0] == pytest.approx(-1.0, abs=1e-3)


def test_a_rig_that_fails_to_reopen_after_lending_is_a_fault_not_lent_forever(tmp_path, monkeypatch):
    from tactile_studio.studio import state as state_module

    state = StudioState(open_rig("sim:ball"), tmp_path)
    notes = []
    state.set_notify_sink(lambda title, body, level: notes.append((title, body, level)))
    try:
        monkeypatch.setattr(state_module, "open_rig", lambda spec: (_ for _ in ()).throw(OSError("no such device")))
        with state.lend_rig():
            pass  # the job succeeds, but the devices do not come back
        assert state.sample().stage_state == "fault" and "no such device" in state.fault
        assert "Unlock" in state.why_no_rig() and notes[-1][0] == "Rig disconnected"
        monkeypatch.undo()
        _command(state, state.post_unlock)
        assert state.rig is not None and state.fault is None and state.sample().stage_state == "idle"
    finally:
        state.close()


# -- issue 12: goals by task, uploads, the goal view, readable strips -----------------------------
def test_goals_are_offered_by_the_rigs_task(tmp_path):
    from tactile_studio.control.goals import offered_goals, truth_from_sidecar

    store = GoalStore(tmp_path)
    store.save(frame(0), name="b", rig="sim:ball", truth={"centroid_mm": [1.0, 2.0]})
    store.save(frame(1), name="s", rig="sim:stick")
    store.save(frame(2), name="any", rig="rig.toml")  # hardware, task not recorded: offered everywhere
    old = tmp_path / "old.json"  # a sidecar written before "task" existed: its sim:* rig says it
    store.save(frame(3), name="old", rig="sim:die")
    old.write_text(json.dumps({k: v for k, v in json.loads(old.read_text()).items() if k != "task"}))
    goals = {g.name: g for g in store.list()}
    assert goals["b"].task == "ball" and goals["s"].task == "stick" and goals["any"].task is None
    assert goals["old"].task == "die"
    mine, others = offered_goals(store.list(), "stick")
    assert sorted(g.name for g in mine) == ["any", "s"] and sorted(g.name for g in others) == ["b", "old"]
    assert len(offered_goals(store.list(), None)[0]) == 4
    # a hand-edited truth keeps only its well-formed fields
    assert truth_from_sidecar({"centroid_mm": [1, "x"], "die_top_face": True, "force_n": 2})["centroid_mm"] is None
    assert truth_from_sidecar([1, 2]) is None and truth_from_sidecar({"die_top_face": 7})["die_top_face"] == 7


def test_the_goals_panel_hides_other_tasks_goals(tmp_path):
    ws = tmp_path / "ws"
    store = GoalStore(ws / "goals")
    store.save(frame(0), name="ball-goal", rig="sim:ball")
    store.save(frame(1), name="stick-goal", rig="sim:stick")
    with Studio(StudioConfig(rig="sim:stick", port=0, workspace=ws)) as studio:
        panel = studio.panels["goals"]
        assert panel.active.options == ("stick-goal",) and studio.state.active_goal == "stick-goal"
        assert "1 goal(s) of other tasks hidden (ball: 1)" in panel.summary.content
        assert job_defs.model_choices(ws / "models", task="stick") == ["bundled"]


def test_uploads_are_checked_previewed_and_a_goal_only_when_accepted(tmp_path):
    from tactile_studio.studio.uploads import inspect_upload

    rig = open_rig("sim:ball")
    try:
        background = rig.sensor.background()
        like = rig.sensor.read()
    finally:
        rig.close()
    stages = []
    ok = inspect_upload(png_bytes(like), "frame.png", NATIVE, background, progress=lambda f, t: stages.append(t))
    assert not ok.suspect and ok.frame.shape == (*NATIVE, 3) and stages[0].startswith("checking frame.png")
    assert any("decoding frame.png: 320x240 px" in t for t in stages)
    noise = inspect_upload(png_bytes(frame(7)), "noise.png", NATIVE, background)
    assert noise.suspect and "may not be a tactile frame" in noise.notes[-1]
    with pytest.raises(RecordingError, match="MB"):
        inspect_upload(b"\x89PNG\r\n\x1a\n" + bytes(33 * 2**20), "huge.png", NATIVE, background)

    ws = tmp_path / "ws"
    with Studio(StudioConfig(port=0, workspace=ws)) as studio:
        panel = studio.panels["goals"]

        class File:
            name, content = "noise.png", png_bytes(frame(7))

        panel.upload._impl.value = File()  # as viser sets it before calling on_upload
        panel._upload()
        assert panel.pending is not None and panel.accept.visible and panel.preview.visible
        assert studio.state.active_goal is None and not list((ws / "goals").glob("*.json"))  # not a goal yet
        assert "warning" in panel.upload_md.content
        panel._accept_upload()
        assert studio.state.active_goal == "noise" and panel.pending is None and not panel.accept.visible
        assert GoalStore(ws / "goals").get("noise").source == "upload"
        # a file announced over the cap is refused before its bytes arrive
        assert panel._transfer_started("big.png", 40 * 2**20) is False
        assert "refused" in panel.upload_md.content


def test_an_oversized_upload_is_dropped_when_the_browser_announces_it():
    from types import SimpleNamespace

    from viser import _messages

    from tactile_studio.studio.uploads import watch_upload_starts

    handlers = {}
    gui = SimpleNamespace(_websock_interface=SimpleNamespace(register_handler=lambda cls, cb: handlers.setdefault(cls, cb)),
                          _current_file_upload_states={"t1": {"filename": "a.png", "transferred_bytes": 512,
                                                              "total_bytes": 1024}, "t2": {}})
    button = SimpleNamespace(_impl=SimpleNamespace(uuid="btn"))
    heard = []
    watch_upload_starts(gui, button, lambda name, size: heard.append((name, size)) or size < 100,
                        lambda name, done, total: heard.append((name, done, total)))
    start = handlers[_messages.FileTransferStartUpload]
    start("c", SimpleNamespace(source_component_uuid="btn", transfer_uuid="t2", filename="big.png", size_bytes=10**9))
    assert "t2" not in gui._current_file_upload_states and heard == [("big.png", 10**9)]  # viser drops its parts
    handlers[_messages.FileTransferPart]("c", SimpleNamespace(source_component_uuid="btn", transfer_uuid="t1"))
    assert heard[-1] == ("a.png", 512, 1024)
    start("c", SimpleNamespace(source_component_uuid="other", transfer_uuid="t1", filename="x", size_bytes=10**9))
    assert "t1" in gui._current_file_upload_states  # another upload button's transfer is not ours


def test_goal_distance_mse_and_centroid_mm():
    from tactile_studio.studio.live import goal_distance, goal_view_image, sensor_mm_per_px

    rig = open_rig("sim:ball")
    try:
        from tactile_studio.control.episode import RigSession, RunConfig

        session = RigSession(rig, RunConfig())
        session.start(np.random.default_rng(3))
        background, goal = session.background, rig.sensor.read()
        session.move(np.array([-2.0, 0.0, 0.0]))  # the ball rolls: its contact moves about 1 mm
        now = rig.sensor.read()
        mm_per_px = sensor_mm_per_px(rig)
    finally:
        rig.close()
    assert mm_per_px == pytest.approx(0.1)
    from tactile_studio.studio.live import contact_centroid_px

    goal_c = contact_centroid_px(goal, background)
    same, _ = goal_distance(goal, goal, background, goal_centroid_px=goal_c, mm_per_px=mm_per_px)
    assert same.mse == 0.0 and same.centroid_mm == pytest.approx(0.0, abs=1e-9)
    moved, now_c = goal_distance(goal, now, background, goal_centroid_px=goal_c, mm_per_px=mm_per_px)
    assert moved.mse > 0 and 0.5 < moved.centroid_mm < 2.0 and "mm** apart" in moved.text("g")
    unknown, _ = goal_distance(goal, now, background, goal_centroid_px=goal_c, mm_per_px=None)
    assert unknown.centroid_mm is None and "mm/px is unknown" in unknown.text("g")
    blank, _ = goal_distance(goal, background, background, goal_centroid_px=goal_c, mm_per_px=0.1)
    assert blank.centroid_mm is None and "no contact now" in blank.text("g")
    view = goal_view_image(goal, now, goal_c=goal_c, now_c=now_c, name="g")
    assert view.shape[1] == 3 * NATIVE[1] + 16 and view.shape[0] > NATIVE[0]


def test_strip_labels_grow_with_their_tiles():
    from tactile_studio.studio.strips import PANEL_SCALE, label_bar, label_height, tile

    assert label_height(128) == 14 and label_height(64 * PANEL_SCALE) >= 30
    big = tile(frame(0), scale=PANEL_SCALE, label="pred 15")
    assert big.shape == (48 * PANEL_SCALE + label_height(64 * PANEL_SCALE), 64 * PANEL_SCALE, 3)
    # three across the ~360 px panel: a tile ~120 px wide, its label bar ~15 px high there
    assert label_height(64 * PANEL_SCALE) * 120 / (64 * PANEL_SCALE) >= 14
    # a long label shrinks a little, then wraps onto a second line (the bar grows); it never spills over
    bar = label_bar("2 mpc_plus 0.96 mm, success", 256)
    assert bar.shape == (2 * label_height(256), 256, 3) and (bar[:, -3:] == bar[0, 0]).all()


def test_models_are_listed_by_their_task(tmp_path):
    from tactile_studio.model.checkpoint import save_checkpoint
    from tactile_studio.model.predictor import TactilePredictor, config_for

    for name, task in (("ball-m", "ball"), ("stick-m", "stick")):
        (tmp_path / name).mkdir()
        model = TactilePredictor(config_for("tiny"), action_std_mm=(3.0, 3.0, 0.3), task=task)
        save_checkpoint(tmp_path / name / "model.pt", model)
    assert job_defs.model_choices(tmp_path) == ["bundled", "ball-m", "stick-m"]
    assert job_defs.model_choices(tmp_path, task="stick") == ["bundled", "stick-m"]
    with pytest.raises(ConfigError, match="trained on the ball task; this rig's task is stick"):
        job_defs.resolve_mpc_model(tmp_path / "ball-m", "stick")
    assert {e.option for e in list_entries(tmp_path / "d", tmp_path / "r", tmp_path)} == {
        "model: ball-m · task ball", "model: stick-m · task stick"}
