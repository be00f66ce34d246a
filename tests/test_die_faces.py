"""The die study's face reader (bench/die_faces.py) reads frames of known faces.

The bank is as the study's (every contact frame of thousands of training episodes) in
miniature: each face pressed turned every 20 degrees and a little off centre. The queries are
the same faces pressed at random turns and places the bank has not seen.
"""

import numpy as np
import pytest
import torch

from tactile_studio.bench.die_faces import FaceClassifier, area, to_float
from tactile_studio.rig import open_rig
from tactile_studio.rig.base import MODEL_SIZE
from tactile_studio.rig.images import to_model_image

FACES = (20, 1, 7, 14)
BANK_YAWS = np.arange(0.0, 360.0, 20.0)
QUERIES = 4  # per face


def press_face(rig, face: int, yaw_deg: float, shift_mm) -> tuple[np.ndarray, int]:
    """The 48x64 frame of the die pressed 0.8 mm with ``face`` on top, and the face the simulator says is on top."""
    task = rig.world.task
    rig.reset(np.random.default_rng(0))
    with rig.world.lock:
        rig.world.data.qpos[task._qadr:task._qadr + 2] = np.asarray(shift_mm) * 1e-3
        rig.world.data.qpos[task._qadr + 3:task._qadr + 7] = task.orientation_with_face_up(face, np.radians(yaw_deg))
    rig.world.settle(0.1)
    rig.press(0.8)
    frame, truth = to_model_image(rig.sensor.read(), MODEL_SIZE), rig.ground_truth().die_top_face
    rig.stage.move_by(0.0, 0.0, 3.0)
    return frame, truth


@pytest.fixture(scope="module")
def pressed_faces():
    rng = np.random.default_rng(5)
    bank, bank_faces, queries, query_faces = [], [], [], []
    with open_rig("sim:die", seed=0) as rig:
        background = to_float(to_model_image(rig.sensor.background(), MODEL_SIZE)[None])[0]
        for face in FACES:
            for yaw in BANK_YAWS:
                frame, truth = press_face(rig, face, yaw, rng.uniform(-1, 1, 2))
                bank.append(frame)
                bank_faces.append(truth)
            for _ in range(QUERIES):
                frame, truth = press_face(rig, face, rng.uniform(0, 360), rng.uniform(-1, 1, 2))
                queries.append(frame)
                query_faces.append(truth)
    assert bank_faces == [f for f in FACES for _ in BANK_YAWS]  # every frame shows the face it was given
    assert query_faces == [f for f in FACES for _ in range(QUERIES)]
    return (to_float(np.stack(bank)), torch.tensor(bank_faces), to_float(np.stack(queries)), np.array(query_faces),
            background)


def test_the_reader_names_the_face_on_top_of_true_frames(pressed_faces):
    bank, bank_faces, queries, truth, background = pressed_faces
    reader = FaceClassifier(background, (24, 32))
    reader.add(bank, bank_faces)
    assert np.mean(reader.classify(queries, "full") == truth) >= 0.9  # 16 of 16 here
    # At a 24x32 model's size the numeral is 2x coarser and the reader mostly fails (the study's
    # "true 24x32" row): what makes a 48x64 die model worth its cost.
    assert np.mean(reader.classify(area(queries, (24, 32)), "model") == truth) <= 0.6


def test_the_reader_answers_only_faces_it_knows(pressed_faces):
    bank, bank_faces, queries, truth, background = pressed_faces
    known = bank_faces.numpy() != 7
    reader = FaceClassifier(background, (24, 32))
    reader.add(bank[known], bank_faces[known])
    read = reader.classify(queries, "full")
    assert not np.any(read == 7)
    assert np.mean(read[truth != 7] == truth[truth != 7]) >= 0.9


def test_blur_alone_takes_the_face_away(pressed_faces):
    """What the study finds in the predictions of a model that blurs: the numeral is gone."""
    bank, bank_faces, queries, truth, background = pressed_faces
    reader = FaceClassifier(background, (24, 32))
    reader.add(bank, bank_faces)
    blurred = torch.nn.functional.avg_pool2d(torch.nn.functional.pad(queries, (3, 3, 3, 3), mode="replicate"), 7, 1)
    assert np.mean(reader.classify(blurred, "full") == truth) <= 0.5
