"""``tactile-studio train``: train the tactile video predictor on a dataset."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the action-conditioned tactile video predictor",
                       description="Train on a dataset made by `collect`; writes OUT/model.pt (atomically, "
                       "resumable), OUT/strip.png (held-out film strip) and OUT/eval.json.")
    p.add_argument("--data", type=Path, required=True, help="dataset directory")
    p.add_argument("--out", type=Path, required=True, help="model directory, e.g. recordings/models/ball")
    p.add_argument("--config", choices=("fast", "paper", "tiny"), default="fast",
                   help="fast (default; predicts at 24x32), paper (the SAVP, for a GPU), tiny (tests)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--lr-decay-steps", type=int, default=0,
                   help="anneal the lr (cosine, to 1/20) over the last this-many steps (default 0: constant); "
                   "with --resume and a larger --steps it fine-tunes a finished model")
    p.add_argument("--val-every", type=int, default=250)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:1 ...")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from tactile_studio.model.evaluate import write_report
    from tactile_studio.model.train import TrainConfig, _distributed, train

    cfg = TrainConfig(config=args.config, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                      lr_decay_steps=args.lr_decay_steps, val_every=args.val_every, seed=args.seed, device=args.device)
    rank, _ = _distributed()
    cancel = threading.Event()
    bar = tqdm(total=cfg.steps, unit="step", dynamic_ncols=True, file=sys.stdout, disable=rank != 0)

    def on_progress(p):
        bar.update(p.step - bar.n)
        val = f", val {p.val_loss:.5f}" if p.val_loss is not None else ""
        bar.set_postfix_str(f"loss {p.loss:.5f}{val}")

    previous = signal.signal(signal.SIGINT, lambda *a: cancel.set())
    try:
        final = train(args.data, args.out, cfg, resume=args.resume, progress=on_progress, cancel=cancel)
    finally:
        signal.signal(signal.SIGINT, previous)
        bar.close()
    if rank != 0:
        return 0
    report = write_report(args.out, args.data, final)
    mse, copy = report["per_step_mse"], report["per_step_copy_last"]
    print(f"{args.out}/model.pt: {final.step} steps in {final.elapsed_s:.0f} s; held-out MSE at step "
          f"{len(mse)}: {mse[-1]:.5f} vs copy-last {copy[-1]:.5f} "
          f"(ratio {report['ratio_last_step']:.2f}); film strip {args.out}/strip.png")
    return 130 if cancel.is_set() else 0
