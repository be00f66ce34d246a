"""Checkpoints that describe themselves, written atomically; bundled models.

A checkpoint holds the predictor's config and weights, the action normalisation, the
task, the dataset manifest it was trained on, the training state (optimizer, step, loss
history, RNG) and a format version. Loading one for another image size or task is a
clear error.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch

from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.fileio import atomic_write_bytes
from tactile_studio.model.predictor import PredictorConfig, TactilePredictor

CHECKPOINT_VERSION = 1
KIND = "tactile-studio predictor"
BUNDLED_DIR = Path(__file__).resolve().parents[1] / "assets" / "models"
BUNDLED = ("ball", "stick", "die")


def save_checkpoint(path: Path, model: TactilePredictor, *, dataset: dict | None = None,
                    training: dict | None = None, half: bool = False) -> None:
    """Write ``model`` (and optionally the training state) to ``path`` atomically.

    Args:
        dataset: the dataset manifest (``meta.json`` content) it was trained on.
        training: optimizer state, step, history, RNG... (absent in bundled models).
        half: store the weights as float16 (bundled models: half the size in git).
    """
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu()
             for k, v in model.state_dict().items()}
    payload = {
        "kind": KIND,
        "format_version": CHECKPOINT_VERSION,
        "config": model.config.to_dict(),
        "state_dict": state,
        "action_std_mm": model.action_std_mm.tolist(),
        "action_bounds_mm": model.action_bounds_mm.tolist(),
        "task": model.task,
        "dataset": dataset,
        "training": training,
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(Path(path), lambda f: f.write(buf.getvalue()))


def read_checkpoint(path: Path) -> dict:
    """The raw payload, validated; RecordingError names the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such checkpoint")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # truncated zip, not a torch file, pickle garbage...
        raise RecordingError(f"{path}: not a readable checkpoint ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("kind") != KIND:
        raise RecordingError(f"{path}: not a tactile-studio predictor checkpoint")
    if payload.get("format_version") != CHECKPOINT_VERSION:
        raise RecordingError(f"{path}: checkpoint format {payload.get('format_version')}, "
                             f"this tool reads format {CHECKPOINT_VERSION}")
    return payload


def bundled_model_path(name: str) -> Path:
    """The shipped model of a simulated task (``ball``, ``stick``, ``die``)."""
    if name not in BUNDLED:
        raise ConfigError(f"no bundled model {name!r}; bundled models: {', '.join(BUNDLED)}")
    return BUNDLED_DIR / f"{name}.pt"


def resolve_model(spec: str | Path) -> Path:
    """A checkpoint path, a run directory holding ``model.pt``, or a bundled task name."""
    if isinstance(spec, str) and spec in BUNDLED:
        return bundled_model_path(spec)
    path = Path(spec)
    return path / "model.pt" if path.is_dir() else path


def load_predictor(spec: str | Path, *, task: str | None = None, image_size: tuple[int, int] | None = None,
                   device: str | torch.device = "cpu") -> TactilePredictor:
    """Load a predictor for inference (eval mode, float32).

    Args:
        spec: see :func:`resolve_model`.
        task: refuse a model trained on another task.
        image_size: refuse a model trained on frames of another size.
    """
    path = resolve_model(spec)
    payload = read_checkpoint(path)
    try:
        cfg = PredictorConfig.from_dict(payload["config"])
        model = TactilePredictor(cfg, action_std_mm=payload["action_std_mm"],
                                 action_bounds_mm=payload["action_bounds_mm"], task=payload.get("task"))
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()})
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise RecordingError(f"{path}: checkpoint does not match this version's predictor ({exc})") from None
    if task is not None and model.task is not None and model.task != task:
        raise ConfigError(f"{path} was trained on the {model.task!r} task, not {task!r}")
    if image_size is not None and tuple(cfg.image_size) != tuple(image_size):
        raise ConfigError(f"{path} takes {tuple(cfg.image_size)} images, the data here is {tuple(image_size)}")
    model.checkpoint_path = path
    model.dataset_meta = payload.get("dataset")
    return model.to(device).eval()


def count_parameters(model: torch.nn.Module) -> int:
    return int(sum(np.prod(p.shape) for p in model.parameters()))


def export_model(src: str | Path, dst: Path) -> Path:
    """Write an inference-only, float16 copy of a checkpoint (no optimizer state): a bundled model."""
    model = load_predictor(src)
    save_checkpoint(Path(dst), model, dataset=model.dataset_meta, half=True)
    return Path(dst)
