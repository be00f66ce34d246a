"""The studio's small things (issue 25 E): labels and banners whole, the legend off the curves,
a run's steps counted as the run counts them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tactile_studio.control.records import RunRecord
from tactile_studio.studio.curves import COLORS, Series, plot_curves
from tactile_studio.studio.live import lent_placeholder
from tactile_studio.studio.recordings import run_view, step_caption
from tactile_studio.studio.strips import BACKGROUND, label_bar, label_height


def test_the_no_active_goal_banner_is_whole_at_the_goal_views_width():
    text = "no active goal: capture or select one in the Goals tab"
    for width in (976, 620, 300):
        img = lent_placeholder((80, width), text, scale=1.4)
        ink = np.argwhere((img != 35).any(axis=2))
        assert ink.size and ink[:, 1].max() < width - 6, (width, ink[:, 1].max())  # nothing runs out at the right
        assert ink[:, 0].min() > 0 and ink[:, 0].max() < 79  # nor at the top or bottom


def test_a_long_label_wraps_instead_of_being_cut():
    width = 256
    short = label_bar("now", width)
    long = label_bar("goal: pressed-centre-of-the-ball uploaded from a photo", width)
    assert short.shape[0] == label_height(width)
    assert long.shape[0] >= 2 * label_height(width)  # more lines, not a cut
    ink = np.argwhere((long != BACKGROUND).any(axis=2))
    assert ink[:, 1].max() < width - 1


def test_the_legend_sits_above_the_axes_and_covers_no_curve():
    steps = np.arange(10, 310, 10)
    train = 4e-3 * np.exp(-steps / 120) + 6e-4
    val = np.linspace(1e-3, 6e-3, 6)  # climbs into the top right corner, where the legend used to be
    plot = plot_curves([Series("training", steps, train), Series("validation", steps[4::5], val, markers=True)],
                       title="loss", log_y=True)
    left, top, right, bottom = plot.frame_px
    x0, y0, x1, y1 = plot.legend_px
    assert y1 <= top and x0 >= left  # a row above the box, not inside it
    corner = plot.image[top:top + (bottom - top) // 4, right - (right - left) // 4:right]
    orange = (np.abs(corner.astype(int) - COLORS[1]).sum(axis=2) < 40).sum()
    assert orange > 20  # the validation curve is drawn there, uncovered


def test_a_twenty_step_run_reads_as_twenty_steps():
    assert step_caption(1, 20, list(range(1, 20))).startswith("step 1 of this 20-step run (steps 0-19; plans at "
                                                               "steps 1-19)")
    rng = np.random.default_rng(0)
    n, horizon = 20, 5
    frames = rng.integers(0, 255, (n + 1, 48, 64, 3), dtype=np.uint8)
    planned = np.arange(n) > 0  # step 0 acts before any plan
    record = RunRecord(controller="mpc", rig="sim:ball", task="ball", goal=frames[-1], goal_model=frames[-1],
                       arrays={"frames": frames, "actions_mm": np.zeros((n, 3)), "planned": planned,
                               "predictions": rng.integers(0, 255, (n, horizon, 48, 64, 3), dtype=np.uint8),
                               "costs": np.linspace(1, 0, n), "replan_s": np.zeros(n)})
    _, text = run_view(Path("mpc-20"), 1, record)
    assert "step 1 of this 20-step run" in text and "of 19" not in text
