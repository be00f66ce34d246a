"""The one command-line front: ``tactile-studio <command> ...``.

Each command lives in ``tactile_studio/commands/<name>.py`` and exposes
``register(subparsers)``, which adds its parser and sets ``func``. The CLI only parses
and reports; the work is done by the same job functions the studio calls.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tactile_studio import __version__
from tactile_studio.errors import TactileStudioError
from tactile_studio.wording import for_cli

COMMANDS = ("studio", "snapshot", "goals", "bench_rig", "stage", "collect", "train", "export_model", "mpc", "bench", "bench_model", "reproduce")
STUDIO_PREFIX = "studio_"  # the top-level studio options, kept apart from the commands' own --rig


def build_parser() -> argparse.ArgumentParser:
    from tactile_studio.commands import studio

    parser = argparse.ArgumentParser(
        prog="tactile-studio",
        description="Touch-based control with deep predictive models (deep tactile MPC). "
        "Without a command, starts the browser studio (the options below are the studio's).",
    )
    parser.add_argument("--version", action="version", version=f"tactile-studio {__version__}")
    studio.add_options(parser, prefix=STUDIO_PREFIX)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"tactile_studio.commands.{name}").register(sub)
    return parser


def error_message(exc: TactileStudioError, args: argparse.Namespace) -> str:
    """What the CLI prints for an error: the driver's "call unlock()" as the shell command that does it."""
    rig = getattr(args, "rig", None)
    return f"error: {for_cli(str(exc), rig if isinstance(rig, str) else None)}"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command is None:  # the bare command starts the studio
            from tactile_studio.commands import studio

            return int(studio.run(args, prefix=STUDIO_PREFIX) or 0)
        return int(args.func(args) or 0)
    except TactileStudioError as exc:
        print(error_message(exc, args), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
