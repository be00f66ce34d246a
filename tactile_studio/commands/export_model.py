"""``tactile-studio export-model``: a small inference-only copy of a trained model."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-model", help="write a float16, inference-only copy of a model (for bundling)",
                       description="Drop the optimizer state and store the weights as float16: the bundled "
                       "models in tactile_studio/assets/models/ are made this way.")
    p.add_argument("src", help="model directory, checkpoint file, or bundled name")
    p.add_argument("dst", type=Path, help="output .pt file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tactile_studio.model.checkpoint import export_model

    out = export_model(args.src, args.dst)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return 0
