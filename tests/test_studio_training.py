"""Training from the studio (issue 12): the CLI's defaults, model names, live loss curves on a
log axis with readable ticks, a verdict against copying the last frame; the run form's defaults
and the cost plot. The last test trains from the page in Debian's chromium and saves
``/tmp/training.png``.
"""

from __future__ import annotations

import shutil
import socket
import threading
from pathlib import Path

import numpy as np
import pytest

from tactile_studio.control import MPC_PLUS
from tactile_studio.control.mpc import MPCConfig
from tactile_studio.data.collect import CollectConfig, collect
from tactile_studio.errors import ConfigError, TactileStudioError
from tactile_studio.model.train import TrainConfig
from tactile_studio.studio.app import Studio, StudioConfig
from tactile_studio.studio.curves import Series, format_tick, linear_ticks, log_ticks, plot_curves
from tactile_studio.studio.job_defs import make_train_job, train_verdict
from tactile_studio.studio.jobs import check_name, cost_plot, curves_plot


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A workspace holding a 4-episode ball dataset, ``datasets/four``."""
    root = tmp_path_factory.mktemp("recordings")
    collect("sim:ball", root / "datasets" / "four", CollectConfig(episodes=4, seed=0))
    return root


@pytest.fixture(scope="module")
def studio(workspace):
    s = Studio(StudioConfig(rig="sim:ball", port=free_port(), workspace=workspace)).start()
    yield s
    s.close()


# -- the plot -----------------------------------------------------------------------------
def test_tick_labels_read_as_numbers_not_zeros():
    assert [format_tick(v) for v in (0, 0.25, 12, 1e-3, 3e-4, 2.5e-5, 1e4, 0.01)] == \
        ["0", "0.25", "12", "1e-3", "3e-4", "2.5e-5", "1e4", "0.01"]
    ticks, lo, hi = log_ticks(8.2e-4, 4.1e-3)  # a training loss falling from 4e-3 to 8e-4
    assert [t.label for t in ticks] == ["1e-3", "2e-3", "3e-3"] and lo < 8.2e-4 and hi > 4.1e-3
    assert [t.label for t in log_ticks(1e-5, 1.0)[0]] == ["1e-5", "1e-4", "1e-3", "0.01", "0.1", "1"]
    narrow, lo, hi = log_ticks(2.1e-3, 2.3e-3)  # too narrow for two ticks: widened to its neighbours
    assert [t.label for t in narrow] == ["2e-3", "3e-3"] and (lo, hi) == (2e-3, 3e-3)
    assert [t.label for t in linear_ticks(0.0, 0.0123)[0]] == ["0", "0.0025", "0.0050", "0.0075", "0.0100",
                                                                "0.0125"]
    for lo, hi in [(1e-9, 1e9), (3e-4, 3.05e-4), (1e-3, 1e-3), (0.02, 0.5), (4e-4, 2e-2)]:
        labels = [t.label for t in log_ticks(lo, hi)[0]]
        assert len(labels) >= 2 and len(set(labels)) == len(labels), labels
        assert all(t.value > 0 for t in log_ticks(lo, hi)[0])


def test_the_loss_plot_has_distinct_log_ticks_and_a_curve_per_series():
    steps = np.arange(10, 310, 10)
    train_loss = 4e-3 * np.exp(-steps / 120) + 6e-4
    plot = plot_curves([Series("training", steps, train_loss),
                        Series("validation", steps[4::5], train_loss[4::5] * 1.2, markers=True)],
                       title="loss", log_y=True)
    labels = [t.label for t in plot.y_ticks]
    assert len(labels) >= 3 and len(set(labels)) == len(labels) and "0" not in labels, labels
    assert plot.image.dtype == np.uint8 and plot.image.ndim == 3
    blue = (np.abs(plot.image.astype(int) - (31, 119, 180)).sum(axis=2) < 40).sum()
    orange = (np.abs(plot.image.astype(int) - (230, 110, 20)).sum(axis=2) < 40).sum()
    assert blue > 300 and orange > 100  # both curves are drawn
    empty = plot_curves([Series("training", [], [])], title="loss", log_y=True)
    assert empty.y_ticks == []  # nothing to draw yet: a note, no axes


def test_the_cost_plot_keeps_every_point_in_view():
    # viser's uPlot kept the y range of the first two points, so a distance that later grew
    # past it left the plot ("stopped at step 9"); every redraw here fits all the points
    y = [2.0, 1.8, 1.5, 1.6, 2.4, 3.9, 5.5, 7.0, 8.2, 9.6]
    plot = cost_plot({"title": "centroid distance per step (px)", "x": list(range(10)), "y": y})
    assert plot.y_ticks[0].value == 0 and plot.y_ticks[-1].value >= max(y)
    assert plot.x_ticks[-1].value >= 9


# -- names, defaults, the job -----------------------------------------------------------------
def test_model_and_dataset_names_are_plain_folder_names():
    assert check_name("model", " ball-fast ") == "ball-fast"
    for bad in ("", "../x", "a/b", ".hidden", "-x", "x" * 65):
        with pytest.raises(TactileStudioError, match="model name"):
            check_name("model", bad)


def test_the_forms_start_from_the_cli_defaults(studio):
    jobs = studio.panels["jobs"]
    train = TrainConfig()
    assert (jobs.train_steps.value, jobs.train_config.value) == (train.steps, train.config)
    assert set(jobs.train_config.options) == {"fast", "paper"}
    cem = MPCConfig().cem  # the CLI's CEM, not the 200 samples the form had
    assert (jobs.cem_samples.value, jobs.cem_iters.value) == (cem.samples, cem.iterations)
    assert (jobs.refine_steps.value, jobs.action_penalty.value, jobs.offset_correction.value) == \
        (MPC_PLUS["refine_steps"], MPC_PLUS["action_penalty"], MPC_PLUS["offset_correction"])
    from tactile_studio.cli import build_parser

    args = build_parser().parse_args(["train", "--data", "d", "--out", "o"])
    assert args.steps is None and args.config is None  # left out: TrainConfig's, the one source


def test_the_run_form_names_the_active_goal(studio):
    jobs = studio.panels["jobs"]
    assert "none active" in jobs.goal_md.content
    studio.state.set_active_goal("goal-007")
    assert "`goal-007`" in jobs.goal_md.content
    studio.state.set_active_goal(None)
    assert "none active" in jobs.goal_md.content


def test_a_training_job_reports_curves_from_the_start_and_a_verdict(workspace, tmp_path):
    data, out = workspace / "datasets" / "four", tmp_path / "models" / "t1"
    reports: list[dict] = []
    result = make_train_job(data, out, steps=20, config="tiny").run(reports.append, threading.Event())
    assert reports[0]["text"].startswith("reading four") and reports[0]["curves"]["log_y"]
    assert [len(s["x"]) for s in reports[0]["curves"]["series"]] == [0, 0]
    training, validation = reports[1]["curves"]["series"]  # the first report from train(): step 2 (validation)
    assert training["x"] == [2] and validation["x"] == [2]
    final = reports[-1]
    assert "copy-last-frame" in final["text"] and result["verdict"] in final["text"]
    assert (out / "eval.json").is_file() and (out / "model.pt").is_file()
    labels = [t.label for t in curves_plot(final["curves"]).y_ticks]
    assert len(labels) >= 2 and len(set(labels)) == len(labels)
    # an existing model is refused unless resumed; a resume continues to the new total
    with pytest.raises(ConfigError, match="already exists"):
        make_train_job(data, out, steps=30, config="tiny")
    with pytest.raises(ConfigError, match="nothing to resume"):
        make_train_job(data, tmp_path / "models" / "none", steps=30, config="tiny", resume=True)
    more = make_train_job(data, out, steps=24, config="tiny", resume=True).run(lambda _: None, threading.Event())
    assert more["steps"] == 24


def test_the_verdict_says_plainly_whether_the_model_beats_copying_the_last_frame():
    good = {"per_step_mse": [1e-4] * 13 + [2.4e-4], "per_step_copy_last": [1e-3] * 14, "ratio_last_step": 0.24}
    assert train_verdict(good) == "beats copy-last-frame: held-out MSE at step 14 is 0.24x copy-last " \
                                  "(2.40e-04 vs 1.00e-03)"
    bad = {"per_step_mse": [2e-3], "per_step_copy_last": [1e-3], "ratio_last_step": 2.0}
    assert train_verdict(bad).startswith("does not beat copy-last-frame: held-out MSE at step 1 is 2.00x")


# -- in the browser ---------------------------------------------------------------------------
def test_training_from_the_page_shows_live_curves_and_the_verdict(studio):
    playwright_api = pytest.importorskip("playwright.sync_api")
    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(chromium).exists():
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")
    jobs = studio.panels["jobs"]
    jobs.train_config.options = ("tiny", "fast", "paper")  # tiny keeps this test short on two shared cores
    with playwright_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True,
                                    args=["--headless", "--no-sandbox", "--disable-gpu"])
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        page.set_default_timeout(60_000)
        page.goto(studio.url)
        page.get_by_role("button", name="STOP").wait_for()
        page.get_by_label("Pause 3D view").check()  # the page is quicker without the software-drawn scene
        page.get_by_role("tab", name="Jobs").click()
        page.get_by_text("Train model", exact=True).click()  # the folder starts closed
        page.get_by_label("Model config").click()
        page.get_by_role("option", name="tiny").click()
        steps = page.get_by_label("Steps", exact=True)
        steps.fill("30")
        steps.press("Enter")
        name = page.locator('xpath=//label[normalize-space()="Model name"]/following::input[1]')
        name.fill("from-the-page")
        name.press("Enter")
        page.get_by_role("button", name="Train", exact=True).click()
        playwright_api.expect(page.locator("p", has_text="Job:").first).to_contain_text("done", timeout=300_000)
        verdict = page.locator("p", has_text="copy-last-frame").first
        playwright_api.expect(verdict).to_contain_text("held-out MSE at step", timeout=60_000)
        assert (studio.state.models_dir / "from-the-page" / "eval.json").is_file()
        curves = studio.runner.status.progress["curves"]
        assert len(curves["series"][0]["x"]) >= 3 and len(curves["series"][1]["x"]) >= 3
        labels = [t.label for t in curves_plot(curves).y_ticks]
        assert len(set(labels)) == len(labels) >= 2, labels
        plot = verdict.locator("xpath=following::img[1]")  # the loss curves, under the verdict
        playwright_api.expect(plot).to_be_visible()
        plot.scroll_into_view_if_needed()
        page.wait_for_timeout(500)
        page.screenshot(path="/tmp/training.png")
        browser.close()
    assert "from-the-page" in jobs.mpc_model.options  # the new model is offered for MPC
