"""Does a stick model predict a lift, a move in the air and a press somewhere else? (issue 26)

From a pressed start (as a run starts, plus one small move for the second context frame) the
simulator executes a fixed plan: up 3.6 mm in three steps (off the cap), 3.6 mm sideways in the
air, down 4.5 mm (pressed again elsewhere; the guard and the window clip it), then a 3.4 mm
drag. The model predicts the same executed actions from the same two context frames. Printed:
per step, the model's MSE to the true frame over copying the last context frame, and the energy
of the model's imprint (its squared difference to the no-contact background) over the true
imprint's (1: as strong as the truth; 0: the model shows the air), medians over ``--starts``
starts. Written: a
film strip of the first two starts (truth above the model's frames, every second step).

Usage (from the repository root)::

    python benchmarks/lift_prediction.py [--model stick] [--starts 4] [--out /tmp/lift_prediction.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from tactile_studio.control.episode import RigSession, RunConfig
from tactile_studio.control.registry import load_model
from tactile_studio.rig import open_rig
from tactile_studio.rig.base import MODEL_SIZE
from tactile_studio.rig.images import to_model_image

PLAN_MM = np.array([(0, 0, 1.2)] * 3 + [(1.2, 0, 0)] * 3 + [(0, 0, -1.5)] * 3 + [(1.0, 0.5, 0)] * 3 + [(0, 0, 0)] * 3,
                   dtype=float)
PRESSED_AGAIN = slice(8, 15)  # the steps after the press that should show a contact


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=None, help="a stick model (default: the bundled bench model)")
    p.add_argument("--starts", type=int, default=4)
    p.add_argument("--out", type=Path, default=Path("/tmp/lift_prediction.png"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model = load_model(args.model, "stick", "bench").eval()
    h, w = model.model_size
    ratios, energies, strips = [], [], []
    for seed in range(args.starts):
        with open_rig("sim:stick", seed=0) as rig:
            session = RigSession(rig, RunConfig())
            session.start(np.random.default_rng(seed))
            background = rig.sensor.background()
            frames = [to_model_image(rig.sensor.read(), MODEL_SIZE)]
            first = session.move(np.array([0.5, -0.5, 0.0]))
            frames.append(to_model_image(rig.sensor.read(), MODEL_SIZE))
            executed, truth = [], []
            for action in PLAN_MM:
                executed.append(session.move(action))
                truth.append(to_model_image(rig.sensor.read(), MODEL_SIZE))
        context = torch.from_numpy(np.stack(frames)[None].astype(np.float32) / 255).permute(0, 1, 4, 2, 3)
        with torch.no_grad():
            state = model.encode_context(context, torch.tensor(first, dtype=torch.float32).view(1, 1, 3))
            pred = model.rollout(state, torch.tensor(np.array(executed), dtype=torch.float32)[None])[0].clamp(0, 1)
            small = model.to_model_images(np.stack(truth))  # (T, 3, h, w)
            last = model.to_model_images(np.stack(frames[-1:]))
            bg = model.to_model_images(background[None])
            ratios.append((((pred - small) ** 2).mean(dim=(1, 2, 3)) / ((last - small) ** 2).mean(dim=(1, 2, 3))).numpy())
            energies.append((((pred - bg) ** 2).mean(dim=(1, 2, 3)) / ((small - bg) ** 2).mean(dim=(1, 2, 3))).numpy())
        if len(strips) < 2:
            def big(x):
                return cv2.resize((x.permute(1, 2, 0).numpy() * 255).astype(np.uint8), (4 * w, 4 * h),
                                  interpolation=cv2.INTER_NEAREST)
            strips.append(np.vstack([np.hstack([big(small[k]) for k in range(0, 15, 2)]),
                                     np.hstack([big(pred[k]) for k in range(0, 15, 2)])]))
    print(f"model {args.model or 'bundled stick'} ({model.config.name}), {args.starts} starts")
    print("step:                " + " ".join(f"{k + 1:5d}" for k in range(15)))
    print("model / copy-last:   " + " ".join(f"{v:5.2f}" for v in np.median(ratios, axis=0)))
    print("imprint energy / true:" + " ".join(f"{v:5.2f}" for v in np.median(energies, axis=0)))
    print(f"after the press (steps {PRESSED_AGAIN.start + 1}-{PRESSED_AGAIN.stop}): the model's imprint has "
          f"{np.median(np.asarray(energies)[:, PRESSED_AGAIN]):.2f} of the true one's energy")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(np.vstack(strips), cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out} (truth above the model, steps 1, 3, ..., 15; two starts)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
