"""``tactile-studio snapshot``: render the sensor's frame, in contact, to a PNG."""

from __future__ import annotations

import argparse
from pathlib import Path

from tactile_studio.errors import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "snapshot",
        help="save the tactile image, pressed into the object, as a PNG",
        description="Reset the rig, press the sensor into the object, optionally make a few "
        "moves, and save the sensor's frame to a PNG so you can look at it.",
    )
    p.add_argument("--rig", default="sim:ball", help="rig spec: sim:ball, sim:stick or sim:die, optionally :bench, :ideal or :plate (default sim:ball, at the bench level)")
    p.add_argument("--out", required=True, type=Path, help="PNG file to write")
    p.add_argument("--press", type=float, default=0.8, metavar="MM",
                   help="how far to press in past first contact, mm (default 0.8; 0 = just touching)")
    p.add_argument("--move", action="append", default=[], metavar="DX,DY,DZ",
                   help="a relative move in mm after pressing; repeat for several (e.g. --move 2,0,0)")
    p.add_argument("--model", action="store_true", help="write the 48x64 model image instead of the native frame")
    p.add_argument("--seed", type=int, default=0, help="seed of the rig's reset and noise (default 0)")
    p.add_argument("--background", type=Path, metavar="PNG",
                   help="simulated rigs: shade over this real no-contact frame instead of the built-in one")
    p.set_defaults(func=run)


def parse_move(text: str) -> tuple[float, float, float]:
    """``"2,0,-0.5"`` -> (2.0, 0.0, -0.5), or a ConfigError that shows the expected form."""
    parts = text.replace(" ", "").split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 3:
        raise ConfigError(f"--move expects three numbers in mm as DX,DY,DZ (e.g. 2,0,0), got {text!r}")
    return values  # type: ignore[return-value]


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from tactile_studio.imageio import write_png
    from tactile_studio.rig import open_rig, to_model_image

    moves = [parse_move(m) for m in args.move]
    if args.out.suffix.lower() != ".png":
        raise ConfigError(f"--out must be a .png file, got {str(args.out)!r}")
    if args.background is not None:
        from tactile_studio.rig.factory import SIM_SPECS, parse_sim_spec
        from tactile_studio.rig.sim.optics import OpticsConfig
        from tactile_studio.rig.sim.rig import open_sim_rig

        sim = parse_sim_spec(args.rig)
        if sim is None:
            raise ConfigError(f"--background applies to simulated rigs ({', '.join(SIM_SPECS)}), not {args.rig!r}")
        rig_cm = open_sim_rig(sim[0], level=sim[1], seed=args.seed,
                              optics=OpticsConfig(background_path=str(args.background)))
    else:
        rig_cm = open_rig(args.rig, seed=args.seed)
    with rig_cm as rig:
        if not rig.is_simulated:
            raise ConfigError("snapshot presses into the object using the simulator's load cell; "
                              "use a sim:* rig (hardware snapshots come with the studio)")
        rig.press(args.press)  # type: ignore[attr-defined]
        for move in moves:
            rig.stage.move_by(*move)
        frame = rig.sensor.read()
        truth = rig.ground_truth()
    image = to_model_image(frame) if args.model else frame
    try:
        write_png(args.out, image)
    except OSError as exc:
        raise ConfigError(f"--out {args.out}: cannot be written ({exc.strerror or exc})") from None
    centroid = "none" if truth.contact_centroid_mm is None else np.array2string(truth.contact_centroid_mm, precision=2, suppress_small=True)
    print(f"wrote {args.out} ({image.shape[1]}x{image.shape[0]}); force {truth.force_n:.2f} N, "
          f"indent {truth.max_indent_mm:.2f} mm, contact area {truth.contact_area_mm2:.1f} mm^2, "
          f"centroid {centroid} mm"
          + (f", die top face {truth.die_top_face}" if truth.die_top_face is not None else "")
          + (f", stick {np.array2string(truth.stick_deflection_deg, precision=1, suppress_small=True)} deg"
             if truth.stick_deflection_deg is not None else ""))
    return 0
