"""``tactile-studio collect``: autonomous random exploration into a dataset directory."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from tactile_studio.commands.sigint import on_ctrl_c


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "collect",
        help="collect random-exploration episodes (the paper's protocol) into a dataset",
        description="Reset, press into the object, take random actions (each held for the action "
        "repeat) with an image every step, lift, save; repeat. Ctrl-C stops cleanly: every "
        "episode already written stays, and --resume continues.",
    )
    p.add_argument("--rig", default="sim:ball", help="sim:ball | sim:stick | sim:die (add :ideal or :bench; default bench) | path/to/rig.toml")
    p.add_argument("--episodes", type=int, required=True, help="episodes the dataset should hold")
    p.add_argument("--out", type=Path, required=True, help="dataset directory, e.g. recordings/datasets/ball")
    p.add_argument("--workers", type=int, default=1, help="parallel collector processes (simulated rigs)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true",
                   help="continue an existing dataset with the same settings; existing episode files are checked "
                   "first, and bad ones are moved to OUT/corrupt/ and collected again")
    p.add_argument("--verify", action="store_true",
                   help="with --resume: decompress and check every existing file in full, not only its structure "
                   "and actions (about 3x slower: 7400 episodes in ~13 s instead of ~5 s)")
    p.add_argument("--steps", type=int, default=None, help="actions per episode (default: 15 ball/stick, 18 die)")
    p.add_argument("--action-xy-mm", type=float, default=6.0, help="random x/y displacement bound per step (mm)")
    p.add_argument("--action-z-mm", type=float, default=None,
                   help="random z displacement bound per step (mm; default: the task's, 6 for the stick and the die, "
                   "0.5 for the ball)")
    p.add_argument("--ceiling-mm", type=float, default=None,
                   help="how far above first contact the sensor may lift (mm; default: the task's, 2 for the stick and "
                   "the die, 0.5 for the ball)")
    p.add_argument("--native", action="store_true", help="also save the native frames (about 25x the disk)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from tactile_studio.data.collect import Cancelled, CollectConfig, collect
    from tactile_studio.errors import ConfigError

    if args.verify and not args.resume:
        raise ConfigError("--verify checks an existing dataset: use it with --resume")

    cfg = CollectConfig(episodes=args.episodes, num_actions=args.steps, action_xy_mm=args.action_xy_mm,
                        action_z_mm=args.action_z_mm, ceiling_mm=args.ceiling_mm, save_native=args.native,
                        seed=args.seed)
    cancel = threading.Event()
    bar = tqdm(total=args.episodes, unit="ep", dynamic_ncols=True, file=sys.stdout)

    shown = []

    def on_progress(p):  # tqdm shows the rate (episodes/s) and the ETA
        for line in p.replaced[len(shown):]:
            bar.write(f"corrupt: {line}")
            shown.append(line)
        bar.update(p.done - bar.n)

    def on_sigint(signum, frame):
        cancel.set()
        bar.write("stopping after the episodes in flight (they are dropped); written episodes are kept")

    def ask(message: str) -> None:  # rig.toml's [reset] kind = "prompt": a person resets the object
        if cancel.is_set():  # Ctrl-C came during the lift: ask nobody
            raise Cancelled
        if sys.stdin is None or sys.stdin.closed:
            raise ConfigError("[reset] kind = \"prompt\" asks a person at this terminal, but standard input is "
                              "closed: run collect from a terminal, or use kind = \"wait\" or \"serial\" in rig.toml")
        bar.clear()
        handler = signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C must end input() at once
        try:
            input(f"{message} — press Enter when done ")
        except (KeyboardInterrupt, EOFError):
            cancel.set()
            bar.write("\nstopping at the reset prompt; written episodes are kept (--resume continues)")
            raise Cancelled from None
        finally:
            signal.signal(signal.SIGINT, handler)
            bar.refresh()
        if cancel.is_set():
            raise Cancelled

    try:
        with on_ctrl_c(on_sigint):
            final = collect(args.rig, args.out, cfg, workers=args.workers, resume=args.resume,
                            progress=on_progress, cancel=cancel, ask=ask, verify=args.verify)
    finally:
        bar.close()
    print(f"{args.out}: {final.done}/{final.total} episodes; {final.written_now} written in "
          f"{final.elapsed_s:.1f} s ({final.episodes_per_s:.1f} ep/s)")
    if final.done:
        from tactile_studio.data.episodes import contact_report

        print(f"contact: {contact_report(args.out).describe()}")
    return 130 if cancel.is_set() else 0
