"""``tactile-studio [studio]``: the browser studio (the default when no command is given)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path


def add_options(p: argparse.ArgumentParser, *, prefix: str = "") -> None:
    """The studio's options; ``prefix`` keeps the top-level parser's names apart from the commands'."""
    p.add_argument("--port", dest=f"{prefix}port", metavar="PORT", type=int, default=8080,
                   help="port to serve on (default 8080; a busy port is an error, 0 = any free port)")
    p.add_argument("--host", dest=f"{prefix}host", metavar="HOST", default="127.0.0.1",
                   help="interface to listen on (default 127.0.0.1; 0.0.0.0 lets your whole network move the stage)")
    p.add_argument("--rig", dest=f"{prefix}rig", metavar="RIG", default="sim:ball",
                   help="sim:ball | sim:stick | sim:die, optionally :ideal or :bench (the default) | path/to/rig.toml (default sim:ball)")
    p.add_argument("--workspace", dest=f"{prefix}workspace", metavar="DIR", type=Path, default=Path("recordings"),
                   help="folder for goals/, datasets/, models/, runs/ (default recordings/)")
    p.add_argument("--allow-origin", dest=f"{prefix}allow_origin", metavar="URL", action="append", default=None,
                   help="also accept connections from pages at URL (scheme://host[:port], repeatable); by default "
                        "only the studio's own page (http://127.0.0.1:PORT, http://localhost:PORT, http://HOST:PORT) "
                        "may connect, so no other web page can move the stage")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "studio",
        help="the browser studio: live sensor, jog, goals, jobs, review (the default command)",
        description="Serve the studio on http://HOST:PORT: watch the tactile sensor live, jog the stage, capture "
        "goal images, collect data, and review datasets and runs.",
    )
    add_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace, *, prefix: str = "") -> int:
    from tactile_studio.fileio import check_directory_path
    from tactile_studio.studio.app import StudioConfig, serve

    check_directory_path(getattr(args, f"{prefix}workspace"), option="--workspace",
                         what="the studio's workspace folder (it is created if missing)")  # before any device opens
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    config = StudioConfig(rig=getattr(args, f"{prefix}rig"), host=getattr(args, f"{prefix}host"),
                          port=getattr(args, f"{prefix}port"), workspace=getattr(args, f"{prefix}workspace"),
                          allow_origins=tuple(getattr(args, f"{prefix}allow_origin") or ()))
    return serve(config)
