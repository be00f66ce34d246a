"""``tactile-studio goals``: list, capture and show goal images from a shell.

The same store as the studio's Goals tab (:mod:`tactile_studio.control.goals`): a goal captured
here shows up there, and the other way round. ``capture`` opens the rig, optionally moves to a
position or presses into the object through the contact guard, and saves the sensor's frame
with the simulator's ground truth where the rig is simulated.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tactile_studio.errors import ConfigError, RecordingError

DEFAULT_DIR = Path("recordings/goals")


def register(sub: argparse._SubParsersAction) -> None:
    from tactile_studio.tasks import TASK_NAMES as SIM_TASKS  # the leaf: no simulator loaded to parse

    p = sub.add_parser(
        "goals",
        help="list, capture or show goal images (the studio's Goals tab, from a shell)",
        description="Goal tactile images in a goals folder (default recordings/goals, the studio's): "
        "each goal is NAME.png, NAME_48x64.png and NAME.json.",
    )
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)

    def with_dir(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
        parser.add_argument("--dir", type=Path, default=DEFAULT_DIR,
                            help=f"the goals folder (default {DEFAULT_DIR}, the studio's)")
        return parser

    listing = with_dir(actions.add_parser("list", help="one line per goal: name, task, rig, time, ground truth"))
    listing.add_argument("--task", choices=SIM_TASKS,
                         help="only the goals a rig of this task is offered (goals of unknown task included)")
    listing.set_defaults(func=run_list)

    capture = with_dir(actions.add_parser(
        "capture", help="open the rig, optionally move or press, and save the sensor's frame as a goal",
        description="Open the rig, optionally move to X Y Z or press into the object, and save the "
        "sensor's frame as a goal (with the simulator's ground truth on a sim:* rig). Moves go through "
        "the contact guard. An existing goal is never overwritten."))
    capture.add_argument("--rig", default="sim:ball",
                         help="rig spec: sim:ball, sim:stick, sim:die (optionally :ideal or :bench) or "
                              "path/to/rig.toml (default sim:ball)")
    capture.add_argument("--name", help="the goal's name (default goal-001, goal-002, ...)")
    capture.add_argument("--seed", type=int, default=0, help="seed of the rig's reset and noise (default 0)")
    where = capture.add_mutually_exclusive_group()
    where.add_argument("--at", nargs=3, type=float, metavar=("X", "Y", "Z"),
                       help="move the sensor to X Y Z mm first (inside the stage's travel box)")
    where.add_argument("--press", type=float, metavar="DEPTH_MM",
                       help="lower the sensor until contact, then press DEPTH_MM deeper (0 = just touching)")
    capture.set_defaults(func=run_capture)

    show = with_dir(actions.add_parser("show", help="a goal's metadata; --out writes its image"))
    show.add_argument("name", help="the goal's name (see goals list)")
    show.add_argument("--out", type=Path, metavar="FILE.png", help="write the goal's native image to this PNG")
    show.set_defaults(func=run_show)


def _existing_store(folder: Path):
    """The goal store at ``folder``, or None where the folder does not exist (it is not created)."""
    from tactile_studio.control.goals import GoalStore
    from tactile_studio.fileio import check_directory_path

    check_directory_path(folder, option="--dir", what="a goals folder")
    return GoalStore(folder) if folder.is_dir() else None


def _when(goal) -> str:
    return goal.time.replace("T", " ")[:19] if goal.time else "-"


def _position(goal) -> str:
    if goal.position_mm is None:
        return "-"
    return "(" + ", ".join(f"{round(float(v), 3) + 0.0:.3f}" for v in goal.position_mm) + ") mm"


def run_list(args: argparse.Namespace) -> int:
    from tactile_studio.control.goals import describe_truth, offered_goals

    store = _existing_store(args.dir)
    goals, skipped = store.scan() if store is not None else ([], [])
    goals, others = offered_goals(goals, args.task)
    if not goals:
        what = f"no {args.task} goals" if args.task else "no goals"
        print(f"{what} in {args.dir}" + (" (the folder does not exist yet)" if store is None else ""))
        print(f"capture one: tactile-studio goals capture --rig sim:{args.task or 'ball'} --press 0.8"
              + ("" if args.dir == DEFAULT_DIR else f" --dir {args.dir}"))
    else:
        print(f"{len(goals)} goal(s) in {args.dir}:")
        rows = [(g.name, g.task or "?", g.rig or "-", _when(g), describe_truth(g)) for g in goals]
        widths = [max(len(r[i]) for r in rows) for i in range(4)]
        for row in rows:
            print("  " + "  ".join(cell.ljust(w) for cell, w in zip(row[:4], widths, strict=True)) + "  " + row[4])
    if others:
        print(f"{len(others)} goal(s) of other tasks not shown (--task {args.task})")
    if skipped:
        print(f"skipped {len(skipped)} unreadable goal file(s):")
        for s in skipped:
            print(f"  {s.describe(args.dir)}")
    return 0


def run_capture(args: argparse.Namespace) -> int:
    from tactile_studio.control.goals import GoalStore, capture_goal, describe_truth
    from tactile_studio.fileio import check_directory_path
    from tactile_studio.rig import open_rig

    check_directory_path(args.dir, option="--dir", what="a goals folder (it is created if missing)")
    store = GoalStore(args.dir)
    if args.name is not None:
        store.check_free(args.name)  # a bad, empty or taken name is refused before the rig opens
    with open_rig(args.rig, seed=args.seed) as rig:
        goal = capture_goal(rig, store, name=args.name, at_mm=args.at, press_mm=args.press)
    native = store.paths(goal.name)[0]
    print(f"captured goal {goal.name}: {native} (task {goal.task or 'unknown'}, at {_position(goal)})")
    print(f"  {describe_truth(goal)}")
    return 0


def run_show(args: argparse.Namespace) -> int:
    from tactile_studio.control.goals import describe_truth
    from tactile_studio.imageio import write_png

    if args.out is not None and args.out.suffix.lower() != ".png":
        raise ConfigError(f"--out must be a .png file, got {str(args.out)!r}")
    if args.out is not None and (args.out.exists() or args.out.is_symlink()):
        raise ConfigError(f"--out {args.out} exists; goals show never overwrites a file (it could be another "
                          "goal's image): give a new path")
    store = _existing_store(args.dir)
    if store is None:
        raise RecordingError(f"no goals folder {args.dir}; give the folder with --dir, or capture a goal first "
                             "(tactile-studio goals capture)")
    name = store.check_name(args.name)
    goals, skipped = store.scan()
    goal = next((g for g in goals if g.name == name), None)
    if goal is None:
        why = next((s.reason for s in skipped if s.path.stem == name), None)
        if why is not None:
            raise RecordingError(f"goal {name!r} in {args.dir} cannot be read: {why}")
        known = ", ".join(g.name for g in goals[:10]) + (", ..." if len(goals) > 10 else "")
        raise RecordingError(f"no goal named {name!r} in {args.dir}"
                             + (f"; the goals there: {known}" if goals else "; the folder holds no goals"))
    native, small, sidecar = store.paths(name)
    try:
        image = store.load(name)
        size, problem = f"{image.shape[1]}x{image.shape[0]}", None
    except RecordingError as exc:
        image, size, problem = None, "unreadable", exc
    t = goal.truth or {}
    print(f"goal:      {goal.name}")
    print(f"task:      {goal.task or 'unknown (offered on every rig)'}")
    print(f"rig:       {goal.rig or '-'}")
    print(f"source:    {goal.source}")
    print(f"time:      {_when(goal)}")
    print(f"position:  {_position(goal)}")
    print(f"image:     {native} ({size}); model image {small.name}; sidecar {sidecar.name}")
    print(f"truth:     {describe_truth(goal)}")
    if t.get("force_n") is not None:
        print(f"force:     {t['force_n']:.2f} N")
    if t.get("object_pos_mm") is not None:
        print("object:    at (" + ", ".join(f"{v:.2f}" for v in t["object_pos_mm"]) + ") mm")
    if args.out is not None:
        if image is None:
            raise RecordingError(f"goal {name!r}: its image cannot be written out: {problem}")
        try:
            write_png(args.out, image)
        except OSError as exc:
            raise ConfigError(f"--out {args.out}: cannot be written ({exc.strerror or exc})") from None
        print(f"wrote {args.out} ({size})")
    return 0
