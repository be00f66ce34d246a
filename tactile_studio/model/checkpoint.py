"""Checkpoints that describe themselves, written atomically; bundled models.

A checkpoint holds the predictor's config and weights, the action normalisation, the
task, the dataset manifest it was trained on, the training state (optimizer, step, loss
history, RNG) and a format version. Loading one for another image size or task is a
clear error.

Opening a checkpoint never runs code: files are read with ``torch.load(weights_only=True)``,
which only rebuilds tensors and plain data, and everything written is first reduced to
tensors, dicts, lists, tuples, str, int, float, bool and None (:func:`plain`), so a file we
wrote always loads that way. A pickle that asks for anything else is refused.
"""

from __future__ import annotations

import io
import math
import pickle
import re
import warnings
from pathlib import Path

import numpy as np
import torch

from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.fileio import atomic_write_bytes
from tactile_studio.model.predictor import PredictorConfig, TactilePredictor
from tactile_studio.tasks import TASK_NAMES

CHECKPOINT_VERSION = 1
KIND = "tactile-studio predictor"
BUNDLED_DIR = Path(__file__).resolve().parents[1] / "assets" / "models"
# The shipped models: one per task trained on the bench level (named by the task) and the
# earlier ones, trained on the ideal level (``<task>-ideal``).
BUNDLED = (*TASK_NAMES, *(f"{t}-ideal" for t in TASK_NAMES))


def bundled_name(task: str, level: str | None = None) -> str:
    """The bundled model for ``task`` on a simulator ``level`` (default, hardware and the plate level: bench)."""
    return f"{task}-ideal" if level == "ideal" else task


def bundled_task(name: str) -> str:
    """The task a bundled model was trained on (``ball-ideal`` -> ``ball``)."""
    return name.split("-", 1)[0]


def plain(obj, where: str = "checkpoint"):
    """``obj`` as only tensors and plain data, which ``torch.load(weights_only=True)`` rebuilds.

    numpy arrays become tensors and numpy scalars Python numbers; anything else that is not
    a tensor, dict, list, tuple, str, int, float, bool or None is a TypeError naming ``where``.
    """
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, torch.Tensor):
        return obj
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where}: key {k!r} is a {type(k).__name__}; keys must be str or int")
            out[k] = plain(v, f"{where}[{k!r}]")
        return out
    if isinstance(obj, (list, tuple)):
        items = [plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return items if isinstance(obj, list) else tuple(items)
    raise TypeError(f"{where} is a {type(obj).__module__}.{type(obj).__qualname__}; a checkpoint holds only "
                    "tensors, dicts, lists, tuples, str, int, float, bool and None")


def save_checkpoint(path: Path, model: TactilePredictor, *, dataset: dict | None = None,
                    training: dict | None = None, half: bool = False) -> None:
    """Write ``model`` (and optionally the training state) to ``path`` atomically.

    Args:
        dataset: the dataset manifest (``meta.json`` content) it was trained on.
        training: optimizer state, step, history, RNG... (absent in bundled models); only
            tensors and plain data (see :func:`plain`), so it loads without unpickling code.
        half: store the weights as float16 (bundled models: half the size in git).
    """
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu()
             for k, v in model.state_dict().items()}
    payload = plain({
        "kind": KIND,
        "format_version": CHECKPOINT_VERSION,
        "config": model.config.to_dict(),
        "state_dict": state,
        "action_std_mm": [float(v) for v in model.action_std_mm],
        "action_bounds_mm": [float(v) for v in model.action_bounds_mm],
        "task": model.task,
        "dataset": dataset,
        "training": training,
    })
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(Path(path), lambda f: f.write(buf.getvalue()))


def _refusal(exc: Exception) -> str:
    """The part of torch's weights-only message that says what the file asked for."""
    found = re.search(r"(Unsupported global: [^\n]*|unsupported GLOBAL [^\n]*|Unsupported operand [^\n]*)", str(exc))
    return f" ({found.group(1).strip()})" if found else ""


def read_checkpoint(path: Path) -> dict:
    """The raw payload, validated; RecordingError names the file and what is wrong.

    Only tensors and plain data are rebuilt (``weights_only=True``): a file that holds
    other Python objects, which could run code while it is opened, is refused unopened.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such checkpoint")
    try:
        with warnings.catch_warnings():  # the weights-only unpickler warns about foreign pickle protocols
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only" not in str(exc).lower():
            raise RecordingError(f"{path}: not a readable checkpoint (UnpicklingError: {exc})") from None
        raise RecordingError(
            f"{path}: refused: it holds Python objects other than tensors and plain data{_refusal(exc)}, and "
            "opening it could run code. A tactile-studio checkpoint holds only tensors, numbers, strings, "
            "lists and dicts; use a model written by `tactile-studio train` or `export-model`.") from None
    except Exception as exc:  # truncated zip, not a torch file, ...
        raise RecordingError(f"{path}: not a readable checkpoint ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("kind") != KIND:
        raise RecordingError(f"{path}: not a tactile-studio predictor checkpoint")
    if payload.get("format_version") != CHECKPOINT_VERSION:
        raise RecordingError(f"{path}: checkpoint format {payload.get('format_version')}, "
                             f"this tool reads format {CHECKPOINT_VERSION}")
    _check_payload(payload, path)
    return payload


def _check_payload(payload: dict, path: Path) -> None:
    """The fields' types and ranges; what the predictor would choke on later, said now."""
    def bad(field: str, why: str):
        raise RecordingError(f"{path}: malformed checkpoint: {field} {why}")

    if not isinstance(payload.get("config"), dict):
        bad("config", "must be a dict of PredictorConfig fields")
    state = payload.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        bad("state_dict", "must map parameter names to tensors")
    for field, positive in (("action_std_mm", True), ("action_bounds_mm", False)):
        values = payload.get(field)
        if (not isinstance(values, (list, tuple)) or len(values) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)):
            bad(field, f"must be 3 numbers (x, y, z in mm), got {values!r}")
        if not all(math.isfinite(v) and (v > 0 if positive else v >= 0) for v in values):
            bad(field, f"must be finite and {'> 0' if positive else '>= 0'}, got {list(values)}")
    if payload.get("task") is not None and not isinstance(payload["task"], str):
        bad("task", f"must be a task name or None, got {payload['task']!r}")
    for field in ("dataset", "training"):
        if payload.get(field) is not None and not isinstance(payload[field], dict):
            bad(field, f"must be a dict or None, got a {type(payload[field]).__name__}")


def bundled_model_path(name: str) -> Path:
    """The shipped model ``name`` (see :data:`BUNDLED`)."""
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
    broken = [name for name, t in model.named_parameters() if not torch.isfinite(t).all()]
    if broken:
        raise RecordingError(f"{path}: {len(broken)} of the model's weight tensors are not finite (NaN or "
                             f"infinite, e.g. {broken[0]}): training diverged or the file is damaged; retrain, "
                             "or resume from an earlier checkpoint")
    std = model.action_std_mm
    if not (np.isfinite(std).all() and (std > 0).all()):  # the buffer in the weights, not only the field
        raise RecordingError(f"{path}: malformed checkpoint: its action normalisation is {std.tolist()} mm, "
                             "it must be finite and > 0 on every axis; retrain on a valid dataset")
    if task is not None and model.task is not None and model.task != task:
        raise ConfigError(f"{path} was trained on the {model.task!r} task, not {task!r}: use a model trained on "
                          f"the {task!r} task" + (f" (the bundled model {task!r})" if task in BUNDLED else ""))
    if image_size is not None and tuple(cfg.image_size) != tuple(image_size):
        raise ConfigError(f"{path} takes {tuple(cfg.image_size)} images, the data here is {tuple(image_size)}")
    model.checkpoint_path = path
    model.dataset_meta = payload.get("dataset")
    return model.to(device).eval()


def count_parameters(model: torch.nn.Module) -> int:
    return int(sum(np.prod(p.shape) for p in model.parameters()))


def export_model(src: str | Path, dst: Path) -> Path:
    """Write an inference-only, float16 copy of a checkpoint (no optimizer state): a bundled model."""
    dst = Path(dst)
    if dst.is_dir():
        raise ConfigError(f"{dst} is a directory; give the file to write, e.g. {dst / 'model.pt'}")
    blocking = next((p for p in dst.parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise ConfigError(f"cannot write {dst}: {blocking} is a file, not a directory")
    source = resolve_model(src)
    if dst.exists():
        same = dst.resolve() == Path(source).resolve()
        raise ConfigError(f"{dst} exists" + (" and is the checkpoint being exported: writing there would replace the "
                                              "training checkpoint (and its optimizer state) with the float16 copy"
                                              if same else "; an export never overwrites a file")
                          + "; give a new file, e.g. " + str(dst.with_name(dst.stem + "-export.pt")))
    model = load_predictor(source)
    save_checkpoint(Path(dst), model, dataset=model.dataset_meta, half=True)
    return Path(dst)
