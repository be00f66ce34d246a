"""``tactile-studio stage``: check a stage from a shell (status, jog, home, unlock, stop).

With a ``rig.toml`` only the stage is opened (no camera needed, so an unplugged camera
never keeps you from stopping), except for ``jog``: it opens the whole rig, so that the contact
guard (on unless ``[guard] enabled = false``) protects the gel. Ctrl-C during ``jog`` stops the
machine (a feed hold: it ramps down and keeps its position) and leaves the stage locked.

A GRBL port belongs to one program at a time: while another one drives the machine (the
studio, a running ``jog``), every command here says which program holds it and how to stop
the machine there; it sends nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import threading

from tactile_studio.commands.sigint import on_ctrl_c
from tactile_studio.errors import StageAlarmError
from tactile_studio.wording import cli_command, for_cli


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "stage",
        help="check a stage: status, jog DX DY DZ, home, unlock, stop",
        description="Talk to the rig's stage from a shell. Positions are machine coordinates in mm; "
        "+z moves the sensor up, away from the object.",
    )
    p.add_argument("--rig", default="sim:ball", help="rig spec: sim:ball, sim:stick, sim:die (optionally :ideal or :bench) or path/to/rig.toml")
    p.add_argument("-v", "--verbose", action="store_true", help="show the driver's log (GRBL lines, warnings)")
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    actions.add_parser("status", help="state, position, limits and machine settings")
    jog = actions.add_parser("jog", help="relative move by DX DY DZ mm, blocking until done")
    for axis in ("dx", "dy", "dz"):
        jog.add_argument(axis, type=float, metavar=axis.upper(), help=f"{axis[1]} move, mm")
    actions.add_parser("home", help="run the machine's homing cycle ($H)")
    actions.add_parser("unlock", help="clear a stop or alarm: reconnect a lost port, reset where GRBL needs it, $X")
    actions.add_parser("stop", help="emergency stop of a moving machine: feed hold, reset only where needed; "
                       "locked until unlock (an idle machine is left idle, sent nothing)")
    p.set_defaults(func=run)


def _fmt(vec) -> str:
    return "(" + ", ".join(f"{float(v):.3f}" for v in vec) + ") mm"


def _print_status(stage, spec: str) -> None:
    limits = stage.limits
    words = lambda text: for_cli(str(text), spec)  # noqa: E731
    print(f"rig:      {spec}")
    print(f"state:    {stage.state}")
    print(f"position: {_fmt(stage.position_mm)}")
    print(f"limits:   x {limits.x_mm}, y {limits.y_mm}, z {limits.z_mm} mm")
    info = getattr(stage, "info", None)
    if callable(info):
        facts = info()
        if "position check" in facts:
            print(f"WARNING: {words(facts['position check'])}")
        for key, value in facts.items():
            print(f"{key}: {words(value)}")


def _open(spec: str, whole_rig: bool):
    """(stage, closer): only the stage of a rig.toml where we can, else the whole rig."""
    from tactile_studio.rig import open_rig

    if spec.strip().endswith(".toml"):
        from tactile_studio.rig.config import SimStageConfig, load_rig_config
        from tactile_studio.rig.rig_build import open_stage

        config = load_rig_config(spec.strip())
        guarded = whole_rig and config.guard is not None
        if not isinstance(config.stage, SimStageConfig) and not guarded:
            stage = open_stage(config)
            return stage, stage.close
    rig = open_rig(spec)
    return rig.stage, rig.close


class _Stopper:
    """Ctrl-C during a move: stop the stage from a thread of its own (``stop()`` works from any
    thread), so that the stop happens even where Python cannot raise KeyboardInterrupt at once
    (in a garbage-collector callback, say: there it would be printed and dropped)."""

    def __init__(self, stage):
        self._stage = stage
        self._thread: threading.Thread | None = None

    @property
    def requested(self) -> bool:
        return self._thread is not None

    def __call__(self, signum, frame) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._stage.stop, name="ctrl-c-stop", daemon=True)
            self._thread.start()

    def wait(self) -> None:
        if self._thread is not None:
            self._thread.join()


@contextlib.contextmanager
def _ctrl_c_stops(stage):
    stopper = _Stopper(stage)
    with on_ctrl_c(stopper):
        yield stopper


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    stage, close = _open(args.rig, whole_rig=args.action == "jog")
    try:
        if args.action == "status":
            _print_status(stage, args.rig)
        elif args.action == "jog":
            with _ctrl_c_stops(stage) as stopper:
                try:
                    stage.move_by(args.dx, args.dy, args.dz)
                except (KeyboardInterrupt, StageAlarmError):
                    if not stopper.requested:
                        raise
            if stopper.requested:
                stopper.wait()
                print(f"stopped by Ctrl-C at {_fmt(stage.position_mm)}; state {stage.state} (run "
                      f"`{cli_command('unlock', args.rig)}` to move again)", file=sys.stderr)
                return 130
            print(f"at {_fmt(stage.position_mm)}")
        elif args.action == "home":
            try:
                stage.home()
            except NotImplementedError:
                print("this stage has no homing cycle", file=sys.stderr)
                return 2
            print(f"homed; at {_fmt(stage.position_mm)}")
        elif args.action == "unlock":
            stage.unlock()
            print(f"unlocked; state {stage.state}, at {_fmt(stage.position_mm)}")
        elif args.action == "stop":
            if stage.state == "idle":  # at rest: a feed hold (or a reset) would only lock it, for nothing
                print(f"nothing to stop: the machine is idle and was sent nothing; at {_fmt(stage.position_mm)}")
            else:
                stage.stop()
                print(f"stopped; state {stage.state} (run `{cli_command('unlock', args.rig)}` to move again)")
    finally:
        close()
    return 0
