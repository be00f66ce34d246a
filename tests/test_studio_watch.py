"""Watching a collection (issue 25, item 7): every recorded frame reaches the watch; the live view gets
the newest a few times a second. A fake clock: no timed test."""

from __future__ import annotations

import numpy as np

from tactile_studio.data.collect import CollectConfig, collect
from tactile_studio.data.episodes import EpisodeStore
from tactile_studio.rig import MODEL_SIZE, to_model_image
from tactile_studio.studio.watch import CollectionWatch


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _frame(level: int) -> np.ndarray:
    return np.full((4, 4, 3), level, np.uint8)


def test_the_preview_is_the_newest_frame_at_most_every_quarter_second():
    clock = Clock()
    watch = CollectionWatch(every_s=0.25, clock=clock)
    watch.observe(0, 0, _frame(1), 1.0)
    assert watch.preview() is None  # no collection running: nothing to show
    watch.begin(3)
    assert watch.preview() is None  # running, no frame yet
    watch.observe(0, 0, _frame(1), 0.5)
    first = watch.preview()
    assert first.frame[0, 0, 0] == 1 and first.text().startswith("**Collection:** episode 1 of 3, step 0, force 0.50 N")
    watch.observe(0, 1, _frame(2), 0.6)
    watch.observe(1, 0, _frame(3), None)
    clock.now = 0.2
    assert watch.preview() is first  # too soon: the frame on show stays
    clock.now = 0.25
    newest = watch.preview()
    assert newest.frame[0, 0, 0] == 3 and "episode 2 of 3, step 0, force not measured" in newest.text()
    watch.end()
    assert watch.preview() is None and not watch.active


def test_a_collection_hands_every_recorded_frame_to_the_watch(tmp_path):
    seen = []
    collect("sim:ball", tmp_path / "d", CollectConfig(episodes=2, num_actions=2, seed=1),
            watch=lambda *args: seen.append(args))
    assert [(e, s) for e, s, _, _ in seen] == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    store = EpisodeStore(tmp_path / "d")
    for episode in (0, 1):
        recorded = store.read(episode)
        frames = [f for e, _, f, _ in seen if e == episode]
        assert np.array_equal(np.stack([to_model_image(f, MODEL_SIZE) for f in frames]), recorded.images)
        assert np.allclose([f for e, _, _, f in seen if e == episode], recorded.optional["force"])
