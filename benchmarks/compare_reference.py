"""The simulated sensor's no-contact frame against a real GelSight Mini's, in numbers.

    python benchmarks/compare_reference.py [--reference ../shared/reference/gelsight-mini/background.png]

Reads the real frame where it lies (it is reference data: never copied into the project)
and prints, for it and for the simulated rig's no-contact frames on both levels: the mean
RGB, the spatial std per channel, the high-pass residual (frame minus a Gaussian blur,
sigma 1.5 px) of the centre (noise and fine texture), the centre-to-corner brightness, and
the 8x8 block-edge ratio (JPEG blocking: 1.00 = none).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

DEFAULT_REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "gelsight-mini" / "background.png"


def stats(rgb: np.ndarray) -> dict[str, str]:
    img = rgb.astype(np.float32)
    h, w = img.shape[:2]
    residual = (img - cv2.GaussianBlur(img, (0, 0), 1.5))[h // 6: 5 * h // 6, w // 5: 4 * w // 5]
    grey = img.mean(axis=2)
    dx = np.abs(np.diff(grey, axis=1))
    cols = np.arange(dx.shape[1])
    corners = np.mean([grey[:30, :30].mean(), grey[:30, -30:].mean(), grey[-30:, :30].mean(), grey[-30:, -30:].mean()])
    fmt = lambda v: " ".join(f"{x:5.1f}" for x in v)  # noqa: E731
    return {"mean RGB": fmt(img.reshape(-1, 3).mean(0)),
            "spatial std RGB": fmt(img.reshape(-1, 3).std(0)),
            "high-pass residual RGB": " ".join(f"{x:5.2f}" for x in residual.reshape(-1, 3).std(0)),
            "centre / corners": f"{grey[h // 2 - 20:h // 2 + 20, w // 2 - 20:w // 2 + 20].mean():5.1f} / {corners:5.1f}",
            "8x8 block-edge ratio": f"{dx[:, cols % 8 == 7].mean() / dx[:, cols % 8 != 7].mean():5.2f}"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE)
    args = ap.parse_args()
    from tactile_studio.imageio import read_image
    from tactile_studio.rig import open_rig

    columns = {}
    if args.reference.is_file():
        columns["real GelSight Mini"] = stats(read_image(args.reference))
    else:
        print(f"(no reference frame at {args.reference}: simulated frames only)")
    for level in ("ideal", "bench"):
        with open_rig(f"sim:ball:{level}", seed=0) as rig:
            columns[f"sim {level}"] = stats(rig.sensor.read())
    names = list(columns)
    print(f"{'':24s}" + "".join(f"{n:>26s}" for n in names))
    for key in columns[names[0]]:
        print(f"{key:24s}" + "".join(f"{columns[n][key]:>26s}" for n in names))


if __name__ == "__main__":
    main()
