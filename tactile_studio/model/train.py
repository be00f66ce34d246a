"""Training the predictor: pixel L2, scheduled sampling, validation, atomic resumable checkpoints.

One job function, :func:`train`, serves the CLI and the studio: it reports through a
progress callback (step, loss, validation loss, the loss history for a live plot) and
stops cleanly on a cancel event. Under ``torchrun --nproc_per_node N`` it trains with
DistributedDataParallel (gloo on CPU, NCCL on CUDA); only rank 0 writes and reports.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler

from tactile_studio.data.dataset import TrainingWindows
from tactile_studio.errors import ConfigError, RecordingError
from tactile_studio.fileio import check_directory_path
from tactile_studio.model.checkpoint import read_checkpoint, save_checkpoint
from tactile_studio.model.predictor import TactilePredictor, config_for
from tactile_studio.tasks import task_spec


@dataclass(frozen=True)
class TrainConfig:
    """Training settings; the defaults train the ``fast`` model on a CPU in minutes."""

    config: str = "fast"  # predictor config: fast | paper | tiny
    steps: int = 3000
    batch_size: int = 32
    lr: float = 1e-3
    lr_decay_steps: int = 0  # the last this-many steps anneal the lr (cosine) to lr_final_fraction * lr; 0: constant
    lr_final_fraction: float = 0.05
    weight_decay: float = 0.0
    val_every: int = 250  # validation and checkpoint interval, steps
    val_batches: int = 8
    teacher_until: float = 0.5  # scheduled sampling: true frames fed back with p decaying 1 -> 0 by this fraction of steps
    context: int | None = None  # None: the task's (2 ball/stick, 3 die)
    sequence: int | None = None  # context + future frames; None: the task's (15, 18)
    val_fraction: float = 0.1
    seed: int = 0
    device: str = "auto"  # auto: CUDA when present, else CPU

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "val_every", "val_batches"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(f"TrainConfig.{name} must be a positive integer, got {v!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ConfigError(f"TrainConfig.lr must be a positive number, got {self.lr!r}")
        if not isinstance(self.lr_decay_steps, int) or not 0 <= self.lr_decay_steps <= self.steps:
            raise ConfigError(f"TrainConfig.lr_decay_steps must be an integer from 0 to steps ({self.steps}), "
                              f"got {self.lr_decay_steps!r}")
        if not 0 < self.lr_final_fraction <= 1:
            raise ConfigError(f"TrainConfig.lr_final_fraction must be in (0, 1], got {self.lr_final_fraction!r}")
        if self.batch_size > MAX_BATCH_SIZE:
            raise ConfigError(f"TrainConfig.batch_size must be at most {MAX_BATCH_SIZE} windows (the paper's is 32), "
                              f"got {self.batch_size}")
        config_for(self.config)  # raises for an unknown name
        _device(self.device)  # raises for a device this machine does not have


MAX_BATCH_SIZE = 4096  # windows per step; beyond it one batch of 48x64 clips alone takes gigabytes


@dataclass(frozen=True)
class TrainProgress:
    step: int
    steps: int
    loss: float
    val_loss: float | None
    elapsed_s: float
    history: list  # [(step, train_loss, val_loss | None)]

    @property
    def eta_s(self) -> float | None:
        return self.elapsed_s / self.step * (self.steps - self.step) if self.step else None


def _device(name: str) -> torch.device:
    """``auto`` (CUDA when present, else the CPU), ``cpu``, ``cuda`` or ``cuda:N``: ConfigError if this
    machine has no such device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ConfigError(f"unknown device {name!r}: use auto, cpu, cuda or cuda:N") from None
    if device.type == "cpu":
        return device
    if device.type != "cuda":
        raise ConfigError(f"device {name!r}: training runs on auto, cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        raise ConfigError(f"device {name!r}: this torch ({torch.__version__}) sees no CUDA GPU; use cpu or auto")
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise ConfigError(f"device {name!r}: this machine has {torch.cuda.device_count()} CUDA GPU(s)")
    return device


def _distributed() -> tuple[int, int]:
    """(rank, world size); initialises the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def learning_rate(step: int, cfg: TrainConfig) -> float:
    """The lr of optimizer step ``step`` (0-based): constant, then a cosine over the last ``lr_decay_steps``.

    A function of the step alone, so a resumed run (even one given more ``steps``) follows it.
    """
    start = cfg.steps - cfg.lr_decay_steps
    if cfg.lr_decay_steps == 0 or step < start:
        return cfg.lr
    t = min(1.0, (step - start + 1) / cfg.lr_decay_steps)
    low = cfg.lr * cfg.lr_final_fraction
    return low + (cfg.lr - low) * 0.5 * (1.0 + math.cos(math.pi * t))


def teacher_probability(step: int, steps: int, until: float) -> float:
    """Scheduled sampling: the chance of feeding back the true previous frame."""
    end = max(1.0, until * steps)
    return max(0.0, 1.0 - step / end)


def _loss(model, batch, device, teacher_prob: float) -> torch.Tensor:
    context = batch["context"].to(device)  # (B, C, 3, H, W)
    future = batch["future"].to(device)  # (B, F, 3, H, W)
    actions = batch["actions"].to(device)  # (B, C+F-1, 3)
    b, f = future.shape[:2]
    size = model.module.model_size if hasattr(model, "module") else model.model_size
    target = F.interpolate(future.flatten(0, 1), size=size, mode="area").view(b, f, 3, *size)
    pred = model(context, actions, teacher=target if teacher_prob > 0 else None, teacher_prob=teacher_prob)
    return F.mse_loss(pred, target)


@torch.no_grad()
def validate(model: TactilePredictor, loader, device, batches: int) -> float:
    model.eval()
    losses = [float(_loss(model, batch, device, 0.0)) for _, batch in zip(range(batches), loader, strict=False)]
    model.train()
    return float(np.mean(losses)) if losses else float("nan")


def _training_state(payload: dict, path: Path) -> dict:
    """The checkpoint's training state, checked: what ``--resume`` needs to continue."""
    state = payload.get("training")
    if state is None:
        raise RecordingError(f"cannot resume {path}: it is an exported, inference-only model (no optimizer state "
                             "or step); train from the dataset into a new --out instead, or put the training "
                             "checkpoint it was exported from there")
    problems = []
    if not isinstance(state.get("optimizer"), dict):
        problems.append("optimizer state missing")
    step = state.get("step")
    if not isinstance(step, int) or isinstance(step, bool) or step < 0:
        problems.append(f"step {step!r} is not an integer >= 0")
    history = state.get("history")
    if not isinstance(history, (list, tuple)) or not all(isinstance(h, (list, tuple)) and len(h) == 3 for h in history):
        problems.append("history is not a list of (step, train loss, val loss)")
    rng = state.get("torch_rng")
    if not (isinstance(rng, torch.Tensor) and rng.dtype == torch.uint8 and rng.dim() == 1):
        problems.append("torch_rng is not a uint8 tensor")
    if problems:
        raise RecordingError(f"cannot resume {path}: malformed training state ({'; '.join(problems)}); "
                             "train into a new --out instead")
    return state


def train(data_dir: Path, out_dir: Path, cfg: TrainConfig, *, resume: bool = False,
          progress: Callable[[TrainProgress], None] | None = None,
          cancel: threading.Event | None = None) -> TrainProgress:
    """Train a predictor on a dataset directory; checkpoints go to ``out_dir/model.pt``.

    Args:
        data_dir: made by ``tactile-studio collect``.
        out_dir: the model directory; ``model.pt`` is rewritten atomically every ``val_every`` steps.
        resume: continue from ``out_dir/model.pt`` (same config and dataset).
        progress: called every few steps and after each validation (rank 0 only).
        cancel: set to stop; a final checkpoint is written first.
    """
    rank, world = _distributed()
    device = _device(cfg.device)
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    torch.manual_seed(cfg.seed + rank)
    out_dir = Path(out_dir)
    ckpt_path = out_dir / "model.pt"
    check_directory_path(out_dir, option="--out", what="a model directory (it is created if missing; the "
                         "checkpoint is written to OUT/model.pt)")
    payload = state = None
    if resume:  # before reading the dataset: a checkpoint that cannot be resumed fails at once
        if not ckpt_path.exists():
            raise RecordingError(f"cannot resume: {ckpt_path} does not exist")
        payload = read_checkpoint(ckpt_path)
        state = _training_state(payload, ckpt_path)
    elif ckpt_path.exists():
        raise ConfigError(f"{ckpt_path} exists; pass --resume to continue it, or choose a new --out")

    probe = TrainingWindows(data_dir, split="all", context=1, future=1)
    task = probe.meta.task
    spec = task_spec(task)  # the authors' context frames and sequence lengths (context + future)
    context = cfg.context or spec.context
    sequence = min(cfg.sequence or spec.sequence, probe.meta.num_actions + 1)
    windows = {split: TrainingWindows(data_dir, split=split, context=context, future=sequence - context,
                                      val_fraction=cfg.val_fraction, seed=cfg.seed, cache_episodes=10**6)
               for split in ("train", "val")}
    if len(windows["val"]) == 0:
        windows["val"] = windows["train"]
    meta = probe.meta.to_json()

    model = TactilePredictor(config_for(cfg.config, context=context),
                             action_std_mm=windows["train"].action_std_mm(),
                             action_bounds_mm=probe.meta.action_bounds_mm, task=task).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, history = 0, []
    if payload is not None:
        if payload["config"] != model.config.to_dict() or (payload.get("dataset") or {}).get("rig") != meta["rig"]:
            raise ConfigError(f"cannot resume {ckpt_path}: it was trained with another config or dataset")
        try:
            model.load_state_dict(payload["state_dict"])
            optimizer.load_state_dict(state["optimizer"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise RecordingError(f"cannot resume {ckpt_path}: its weights or optimizer state do not fit "
                                 f"this model ({exc.__class__.__name__}: {exc})") from None
        step, history = state["step"], [tuple(h) for h in state["history"]]
        torch.set_rng_state(state["torch_rng"])

    train_model = model
    if world > 1:
        train_model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device] if device.type == "cuda" else None)
    sampler = (DistributedSampler(windows["train"], seed=cfg.seed + step) if world > 1
               else RandomSampler(windows["train"], replacement=True, num_samples=10**9,
                                  generator=torch.Generator().manual_seed(cfg.seed + step)))
    loader = DataLoader(windows["train"], batch_size=cfg.batch_size, sampler=sampler, drop_last=True)
    val_loader = DataLoader(windows["val"], batch_size=cfg.batch_size, shuffle=False)

    def checkpoint():  # only tensors and plain data (see checkpoint.plain): it loads with weights_only=True
        if rank == 0:
            save_checkpoint(ckpt_path, model, dataset=meta, training={
                "optimizer": optimizer.state_dict(), "step": step, "history": history,
                "torch_rng": torch.get_rng_state(), "train_config": asdict(cfg)})

    start = time.perf_counter()
    last = TrainProgress(step, cfg.steps, float("nan"), None, 0.0, history)
    running: list[float] = []
    batches = iter(loader)
    train_model.train()
    while step < cfg.steps:
        if cancel is not None and cancel.is_set():
            break
        try:
            batch = next(batches)
        except StopIteration:  # the distributed sampler runs out each epoch
            if world > 1:
                sampler.set_epoch(step)
            batches = iter(loader)
            batch = next(batches)
        loss = _loss(train_model, batch, device, teacher_probability(step, cfg.steps, cfg.teacher_until))
        if not torch.isfinite(loss):
            checkpoint()
            raise RecordingError(f"training diverged at step {step} (loss {float(loss)}); try a lower --lr")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(step, cfg)
        optimizer.step()
        step += 1
        running.append(float(loss.detach()))
        val = None
        if step % cfg.val_every == 0 or step == cfg.steps:
            val = validate(model, val_loader, device, cfg.val_batches)
            history.append((step, float(np.mean(running[-cfg.val_every:])), val))
            checkpoint()
        if rank == 0 and progress is not None and (step % 10 == 0 or val is not None):
            last = TrainProgress(step, cfg.steps, float(np.mean(running[-10:])), val,
                                 time.perf_counter() - start, history)
            progress(last)
    if step % cfg.val_every != 0:  # cancelled between checkpoints: keep the work done
        checkpoint()
    if world > 1:
        dist.barrier()
    return TrainProgress(step, cfg.steps, float(np.mean(running[-10:])) if running else float("nan"),
                         history[-1][2] if history else None, time.perf_counter() - start, history)
