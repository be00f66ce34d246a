"""The predictor and its training: shapes, learning, checkpoints, errors, DDP."""

import math
import os
import subprocess
import sys

import pytest
import torch

from tactile_studio.data.collect import CollectConfig, collect
from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.model.checkpoint import BUNDLED, bundled_model_path, bundled_task, load_predictor, save_checkpoint
from tactile_studio.model.predictor import CONFIGS, TactilePredictor, config_for
from tactile_studio.model.train import TrainConfig, learning_rate, train


@pytest.fixture(scope="module")
def ball_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ball")
    collect("sim:ball", root, CollectConfig(episodes=8, seed=0))
    return root


@pytest.mark.parametrize("name", ["tiny", "fast", "sharp", "paper"])
def test_every_config_builds_and_predicts_batched(name):
    model = TactilePredictor(config_for(name, context=2)).eval()
    context = torch.rand(3, 2, 3, 48, 64)
    actions = torch.randn(3, 1 + 4, 3)
    with torch.no_grad():
        out = model.predict(context, actions)
    h, w = model.model_size
    assert out.shape == (3, 4, 3, h, w)
    assert 0.0 <= float(out.min()) and float(out.max()) <= 1.0


def test_one_context_encoding_serves_many_samples_and_matches_the_batched_call():
    model = TactilePredictor(config_for("tiny", context=2)).eval()
    context = torch.rand(1, 2, 3, 48, 64)
    past = torch.randn(1, 1, 3)
    future = torch.randn(5, 6, 3)
    with torch.no_grad():
        shared = model.rollout(model.encode_context(context, past), future)
        batched = model.predict(context.expand(5, -1, -1, -1, -1), torch.cat([past.expand(5, -1, -1), future], dim=1))
    assert shared.shape == (5, 6, 3, 24, 32)
    assert torch.allclose(shared, batched, atol=1e-5)


def _laplacian_energy(frames: torch.Tensor) -> torch.Tensor:
    """(T, 3, h, w) -> (T,) mean squared Laplacian: the image's fine detail."""
    kernel = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]]).expand(3, 1, 3, 3)
    return (torch.nn.functional.conv2d(frames, kernel, groups=3)[..., 2:-2, 2:-2] ** 2).mean(dim=(1, 2, 3))


@pytest.mark.parametrize("name, kept", [("fast", False), ("sharp", True)])
def test_the_sharp_config_keeps_the_last_real_frames_detail_over_the_horizon(name, kept):
    """Every step moves the image by a constant 0.5 px flow (the fields' biases): the fast config
    re-samples its own previous prediction each step, which blurs it step by step; the sharp
    config samples the last real frame once per step, so step 15 is as sharp as step 1."""
    torch.manual_seed(0)
    model = TactilePredictor(config_for(name, context=2)).eval()
    core = model.core
    gh, gw = model.config.flow_grid
    bound = model.config.max_cumulative_flow_px if model.config.sharp_warp else model.config.max_flow_px
    with torch.no_grad():
        core.fields.weight.zero_()
        bias = core.fields.bias.view(5, gh * gw)
        bias[0] = bound * math.atanh(0.5 / bound)  # 0.5 px in x
        bias[1] = 0.0
        bias[2], bias[3], bias[4] = 20.0, -20.0, -20.0  # the moved frame only
        context = torch.rand(1, 2, 3, 48, 64)  # pixel noise: all fine detail
        out = model.predict(context, torch.zeros(1, 1 + 15, 3))[0]
    energy = _laplacian_energy(out)
    assert (energy[-1] / energy[0] > 0.9) == kept
    assert (energy[-1] / energy[0] < 0.5) == (not kept)  # fast: 0.33 here


def test_wrong_number_of_context_frames_is_refused():
    model = TactilePredictor(config_for("tiny", context=3))
    with pytest.raises(ValueError, match="3 context frames"):
        model.predict(torch.rand(1, 2, 3, 48, 64), torch.randn(1, 5, 3))


def test_a_few_training_steps_lower_the_loss(ball_data, tmp_path):
    first = train(ball_data, tmp_path / "a", TrainConfig(config="tiny", steps=3, val_every=3, batch_size=8))
    more = train(ball_data, tmp_path / "b", TrainConfig(config="tiny", steps=120, val_every=40, batch_size=8, lr=3e-3))
    assert more.history[-1][2] < 0.9 * first.history[-1][2]  # held-out loss
    assert more.history[-1][1] < 0.9 * first.history[-1][1]  # training loss


def test_the_lr_is_constant_then_anneals_over_the_last_steps():
    cfg = TrainConfig(steps=100, lr=1e-3, lr_decay_steps=40, lr_final_fraction=0.05)
    lrs = [learning_rate(step, cfg) for step in range(100)]
    assert lrs[:60] == [1e-3] * 60
    assert all(a >= b for a, b in zip(lrs[59:], lrs[60:], strict=False)) and lrs[60] < 1e-3
    assert lrs[-1] == pytest.approx(5e-5)
    assert [learning_rate(s, TrainConfig(steps=100)) for s in (0, 99)] == [1e-3, 1e-3]
    with pytest.raises(ConfigError, match="lr_decay_steps"):
        TrainConfig(steps=10, lr_decay_steps=11)


def test_resuming_with_an_annealed_lr_fine_tunes_a_finished_model(ball_data, tmp_path):
    out = tmp_path / "m"
    train(ball_data, out, TrainConfig(config="tiny", steps=20, val_every=10, batch_size=4))
    cfg = TrainConfig(config="tiny", steps=30, val_every=10, batch_size=4, lr_decay_steps=10)
    resumed = train(ball_data, out, cfg, resume=True)
    assert resumed.step == 30
    state = torch.load(out / "model.pt", weights_only=True)["training"]  # plain data: no code to unpickle
    assert state["optimizer"]["param_groups"][0]["lr"] == pytest.approx(learning_rate(29, cfg))


def test_save_resume_and_load_round_trip(ball_data, tmp_path):
    out = tmp_path / "m"
    cfg = TrainConfig(config="tiny", steps=20, val_every=10, batch_size=4)
    train(ball_data, out, cfg)
    with pytest.raises(ConfigError, match="--resume"):
        train(ball_data, out, cfg)
    resumed = train(ball_data, out, TrainConfig(config="tiny", steps=30, val_every=10, batch_size=4), resume=True)
    assert resumed.step == 30 and [h[0] for h in resumed.history] == [10, 20, 30]
    model = load_predictor(out, task="ball", image_size=(48, 64))
    assert model.task == "ball" and model.context_frames == 2
    assert not model.training
    saved = tmp_path / "again.pt"
    save_checkpoint(saved, model, half=True)
    again = load_predictor(saved)
    x, a = torch.rand(1, 2, 3, 48, 64), torch.randn(1, 4, 3)
    with torch.no_grad():
        assert torch.allclose(model.predict(x, a), again.predict(x, a), atol=2e-2)


def test_corrupt_and_mismatched_checkpoints_are_clear_errors(ball_data, tmp_path):
    out = tmp_path / "m"
    train(ball_data, out, TrainConfig(config="tiny", steps=2, val_every=2, batch_size=4))
    path = out / "model.pt"
    with pytest.raises(ConfigError, match="trained on the 'ball' task"):
        load_predictor(path, task="die")
    with pytest.raises(ConfigError, match="takes \\(48, 64\\) images"):
        load_predictor(path, image_size=(96, 128))
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 3])
    with pytest.raises(RecordingError, match="cut.pt: not a readable checkpoint"):
        load_predictor(tmp_path / "cut.pt")
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(RecordingError, match="not a tactile-studio predictor"):
        load_predictor(tmp_path / "other.pt")
    with pytest.raises(RecordingError, match="no such checkpoint"):
        load_predictor(tmp_path / "missing.pt")
    with pytest.raises(ConfigError, match="bundled models"):
        bundled_model_path("marble")


def test_shipped_configs_all_load():
    for name in CONFIGS:
        assert config_for(name).name == name
    with pytest.raises(ValueError, match="choose one of"):
        config_for("huge")


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_models_load_and_predict(name):
    path = bundled_model_path(name)
    if not path.exists():
        pytest.skip(f"{path} not built yet")
    model = load_predictor(name, task=bundled_task(name))
    c = model.context_frames
    with torch.no_grad():
        out = model.predict(torch.rand(2, c, 3, 48, 64), torch.zeros(2, c - 1 + 15, 3))
    assert out.shape == (2, 15, 3, *model.model_size)


def test_ddp_with_two_cpu_processes_runs_a_few_steps(ball_data, tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
         "-m", "tactile_studio.cli", "train", "--data", str(ball_data), "--out", str(out), "--config", "tiny",
         "--steps", "6", "--val-every", "3", "--batch-size", "4", "--device", "cpu"],
        capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    model = load_predictor(out)
    assert model.task == "ball"
    assert (out / "strip.png").exists()


def test_the_train_command_offers_every_shipped_config():
    from tactile_studio.cli import build_parser

    for name in CONFIGS:
        args = build_parser().parse_args(["train", "--data", "d", "--out", "o", "--config", name])
        assert args.config == name
