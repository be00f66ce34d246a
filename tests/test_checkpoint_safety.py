"""Opening a model file never runs code; malformed checkpoints and resumes are clear errors."""

import contextlib
import pickle

import numpy as np
import pytest
import torch

from tactile_studio.cli import main
from tactile_studio.data.collect import CollectConfig, collect
from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.model.checkpoint import (
    BUNDLED,
    CHECKPOINT_VERSION,
    KIND,
    bundled_model_path,
    bundled_task,
    export_model,
    load_predictor,
    read_checkpoint,
    save_checkpoint,
)
from tactile_studio.model.predictor import TactilePredictor, config_for
from tactile_studio.model.train import TrainConfig, train


class CreatesAFile:
    """Unpickled by a trusting loader, this opens (creates) ``path``: a stand-in for any payload."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def crafted(path, marker, how):
    """A file that looks like one of our checkpoints but carries ``CreatesAFile(marker)``."""
    payload = {"kind": KIND, "format_version": CHECKPOINT_VERSION, "config": CreatesAFile(marker)}
    if how == "torch.save":
        torch.save(payload, path)
    else:
        with open(path, "wb") as f:
            pickle.dump(payload, f)
    return path


@pytest.fixture(scope="module")
def ball_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ball")
    collect("sim:ball", root, CollectConfig(episodes=4, seed=0))
    return root


@pytest.mark.parametrize("how", ["torch.save", "pickle.dump"])
def test_a_crafted_pickle_is_refused_and_its_payload_does_not_run(tmp_path, how):
    marker = tmp_path / "payload-ran"
    path = crafted(tmp_path / "model.pt", marker, how)
    for load in (read_checkpoint, load_predictor):
        with pytest.raises(RecordingError, match=r"model\.pt: refused: it holds Python objects") as err:
            load(path)
        assert "could run code" in str(err.value)
        assert not marker.exists()
    # The file is a real threat: a trusting load runs the payload (so the test above can fail).
    with contextlib.suppress(RuntimeError):  # a bare pickle runs, then fails torch's magic-number check
        torch.load(path, weights_only=False)
    assert marker.exists()


def test_the_mpc_command_refuses_a_crafted_model_without_running_it(tmp_path, capsys):
    import cv2

    marker = tmp_path / "payload-ran"
    path = crafted(tmp_path / "evil.pt", marker, "torch.save")
    goal = tmp_path / "goal.png"
    cv2.imwrite(str(goal), np.full((48, 64, 3), 90, np.uint8))
    code = main(["mpc", "--rig", "sim:ball", "--model", str(path), "--goal", str(goal), "--out", str(tmp_path / "run")])
    assert code == 2 and "refused" in capsys.readouterr().err
    assert not marker.exists() and not (tmp_path / "run").exists()


def test_checkpoints_we_write_hold_only_plain_data(tmp_path):
    model = TactilePredictor(config_for("tiny"), action_std_mm=(3.0, 3.0, 0.3), task="ball")
    training = {"step": np.int64(7), "losses": np.array([0.5, 0.25]), "history": [(1, np.float32(0.5), None)],
                "torch_rng": torch.get_rng_state()}
    save_checkpoint(tmp_path / "m.pt", model, training=training)
    back = torch.load(tmp_path / "m.pt", weights_only=True)["training"]
    assert back["step"] == 7 and type(back["step"]) is int
    assert torch.equal(back["losses"], torch.tensor([0.5, 0.25], dtype=torch.float64))
    assert back["history"] == [(1, 0.5, None)] and type(back["history"][0][1]) is float
    # Anything that would need code to rebuild is refused when writing, and nothing is written.
    with pytest.raises(TypeError, match=r"checkpoint\['training'\]\['rng'\] is a numpy.random"):
        save_checkpoint(tmp_path / "bad.pt", model, training={"rng": np.random.default_rng(0)})
    assert not (tmp_path / "bad.pt").exists()


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_models_hold_only_plain_data(name):
    payload = torch.load(bundled_model_path(name), map_location="cpu", weights_only=True)
    assert payload["task"] == bundled_task(name) and payload["training"] is None
    assert all(v.dtype in (torch.float16, torch.int64) for v in payload["state_dict"].values())


@pytest.mark.parametrize("field, value, message", [
    ("action_std_mm", [float("nan"), 1.0, 1.0], "action_std_mm must be finite and > 0"),
    ("action_std_mm", [0.0, 1.0, 1.0], "action_std_mm must be finite and > 0"),
    ("action_bounds_mm", [6.0, 6.0], "action_bounds_mm must be 3 numbers"),
    ("state_dict", {"w": [1, 2]}, "state_dict must map parameter names to tensors"),
    ("training", [1, 2], "training must be a dict or None"),
])
def test_malformed_fields_are_named(tmp_path, field, value, message):
    model = TactilePredictor(config_for("tiny"), task="ball")
    save_checkpoint(tmp_path / "m.pt", model)
    payload = torch.load(tmp_path / "m.pt", weights_only=True)
    payload[field] = value
    torch.save(payload, tmp_path / "m.pt")
    with pytest.raises(RecordingError, match=f"m.pt: malformed checkpoint: {message}"):
        load_predictor(tmp_path / "m.pt")


def test_a_nan_normalisation_in_the_weights_is_refused(tmp_path):
    model = TactilePredictor(config_for("tiny"), task="ball")
    save_checkpoint(tmp_path / "m.pt", model)
    payload = torch.load(tmp_path / "m.pt", weights_only=True)
    payload["state_dict"]["action_std"] = torch.tensor([float("inf"), 1.0, 1.0])
    torch.save(payload, tmp_path / "m.pt")
    with pytest.raises(RecordingError, match="action normalisation is \\[inf, 1.0, 1.0\\] mm"):
        load_predictor(tmp_path / "m.pt")


def test_resuming_an_exported_model_is_a_clear_error(ball_data, tmp_path):
    train(ball_data, tmp_path / "m", TrainConfig(config="tiny", steps=2, val_every=2, batch_size=4))
    export_model(tmp_path / "m", tmp_path / "exported" / "model.pt")
    with pytest.raises(RecordingError, match="exported, inference-only model .* train from the dataset"):
        train(ball_data, tmp_path / "exported", TrainConfig(config="tiny", steps=4, val_every=2, batch_size=4),
              resume=True)
    # ... and a training state that was tampered with names what is wrong.
    payload = torch.load(tmp_path / "m" / "model.pt", weights_only=True)
    payload["training"]["step"] = "two"
    torch.save(payload, tmp_path / "m" / "model.pt")
    with pytest.raises(RecordingError, match="malformed training state \\(step 'two' is not an integer"):
        train(ball_data, tmp_path / "m", TrainConfig(config="tiny", steps=4, val_every=2, batch_size=4), resume=True)


def test_train_and_collect_refuse_a_file_as_out(ball_data, tmp_path, capsys):
    file = tmp_path / "notes.txt"
    file.write_text("keep me")
    with pytest.raises(ConfigError, match="notes.txt is a file, not a directory"):
        train(ball_data, file, TrainConfig(config="tiny", steps=2, val_every=2, batch_size=4))
    with pytest.raises(ConfigError, match="notes.txt is a file, not a directory"):
        collect("sim:ball", file / "sub", CollectConfig(episodes=1))
    for argv in (["train", "--data", str(ball_data), "--out", str(file), "--config", "tiny", "--steps", "2"],
                 ["collect", "--episodes", "1", "--out", str(file)]):
        assert main(argv) == 2
        assert "is a file, not a directory" in capsys.readouterr().err
    assert file.read_text() == "keep me"


def test_export_refuses_a_directory_or_a_file_in_the_way(tmp_path):
    (tmp_path / "dir").mkdir()
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="dir is a directory; give the file to write, e.g. .*dir/model.pt"):
        export_model("ball", tmp_path / "dir")
    with pytest.raises(ConfigError, match="file is a file, not a directory"):
        export_model("ball", tmp_path / "file" / "model.pt")
    out = export_model("ball", tmp_path / "dir" / "model.pt")
    assert load_predictor(out, task="ball").task == "ball"
