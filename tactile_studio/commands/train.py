"""``tactile-studio train``: train the tactile video predictor on a dataset.

The defaults are :class:`~tactile_studio.model.train.TrainConfig`'s, the same the studio's
Train form starts from: an option left out is not passed on, and ``--help`` reads them from
there (importing torch only then, so the other commands start quickly).
"""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

from tactile_studio.commands.sigint import on_ctrl_c

# the options whose default is TrainConfig's field of the same name
CONFIG_OPTIONS = ("config", "steps", "batch_size", "lr", "lr_decay_steps", "val_every", "seed", "device")


class _TrainConfigDefaults(argparse.HelpFormatter):
    """Shows TrainConfig's default after each of :data:`CONFIG_OPTIONS` in ``--help``."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.dest in CONFIG_OPTIONS:
            from tactile_studio.model.train import TrainConfig

            text = f"{text} (default: {getattr(TrainConfig(), action.dest)})".lstrip()
        return text.replace("%", "%%")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the action-conditioned tactile video predictor",
                       description="Train on a dataset made by `collect`; writes OUT/model.pt (atomically, "
                       "resumable), OUT/strip.png (held-out film strip) and OUT/eval.json.",
                       formatter_class=_TrainConfigDefaults)
    p.add_argument("--data", type=Path, required=True, help="dataset directory")
    p.add_argument("--out", type=Path, required=True, help="model directory, e.g. recordings/models/ball")
    p.add_argument("--config", choices=("fast", "sharp", "full", "paper", "tiny"), default=None,
                   help="fast (predicts at 24x32, for a CPU), sharp (fast plus a cumulative warp of the last "
                        "real frame, which keeps the imprint's detail), full (fast at the recorded 48x64, where "
                        "the die's numerals live; 4x the compute), paper (the SAVP, for a GPU), tiny (tests)")
    p.add_argument("--steps", type=int, default=None, help="optimizer steps in all")
    p.add_argument("--batch-size", type=int, default=None, help="training windows per step")
    p.add_argument("--lr", type=float, default=None, help="Adam learning rate")
    p.add_argument("--lr-decay-steps", type=int, default=None,
                   help="anneal the lr (cosine, to 1/20) over the last this-many steps (0: constant); "
                   "with --resume and a larger --steps it fine-tunes a finished model")
    p.add_argument("--val-every", type=int, default=None, help="validation and checkpoint interval, steps")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--seed", type=int, default=None, help="seeds the train/validation split and the weights")
    p.add_argument("--device", default=None, help="auto (CUDA when present), cpu, cuda, cuda:1 ...")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from tactile_studio.model.evaluate import write_report
    from tactile_studio.model.train import TrainConfig, _distributed, train

    cfg = TrainConfig(**{name: getattr(args, name) for name in CONFIG_OPTIONS if getattr(args, name) is not None})
    rank, _ = _distributed()
    cancel = threading.Event()
    bar = tqdm(total=cfg.steps, unit="step", dynamic_ncols=True, file=sys.stdout, disable=rank != 0)

    def on_progress(p):
        bar.update(p.step - bar.n)
        val = f", val {p.val_loss:.5f}" if p.val_loss is not None else ""
        bar.set_postfix_str(f"loss {p.loss:.5f}{val}")

    try:
        with on_ctrl_c(lambda *a: cancel.set()):
            final = train(args.data, args.out, cfg, resume=args.resume, progress=on_progress, cancel=cancel)
    finally:
        bar.close()
    if rank != 0:
        return 0
    report = write_report(args.out, args.data, final)
    mse, copy = report["per_step_mse"], report["per_step_copy_last"]
    print(f"{args.out}/model.pt: {final.step} steps in {final.elapsed_s:.0f} s; held-out MSE at step "
          f"{len(mse)}: {mse[-1]:.5f} vs copy-last {copy[-1]:.5f} "
          f"(ratio {report['ratio_last_step']:.2f}); film strip {args.out}/strip.png")
    return 130 if cancel.is_set() else 0
