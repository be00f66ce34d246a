"""How long ``tactile-studio stage --rig rig.toml status`` takes against a fake GRBL board, beside
``python -c "import numpy, serial"`` (what the GRBL driver itself needs), run interleaved; and
``tactile-studio stage --help`` (the parser alone) beside ``python -c "pass"``.

    python benchmarks/cli_startup.py [--runs 15] [--before DIR]

Serves the fake board of the tests (``tests/fakes/grbl_device.py``) on a pty in this process,
writes a rig.toml naming it (the camera is never opened by ``status``), and runs each command
``--runs`` times in turn, in fresh processes. ``--before DIR`` adds the same command run from
another checkout (``PYTHONPATH=DIR``), e.g. an export of an older commit. Prints the median,
min and max wall time of each, and which of numpy, cv2, torch, mujoco, viser the command loaded.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.fakes.grbl_device import FakeGrbl  # noqa: E402

HEAVY = ("numpy", "serial", "cv2", "torch", "mujoco", "viser")
LOADED_PY = ("import sys, runpy; sys.argv = ['tactile-studio', *sys.argv[1:]]\n"
             "from tactile_studio.cli import main\nmain()\n"
             f"print('loaded:', ' '.join(m for m in {HEAVY!r} if m in sys.modules), file=sys.stderr)")


def timed(command: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, env=env, cwd=tempfile.gettempdir())
    return time.perf_counter() - t0


def loaded(args: list[str], env: dict) -> str:
    # run from elsewhere: ``python -c`` puts the working directory ahead of PYTHONPATH
    out = subprocess.run([sys.executable, "-c", LOADED_PY, *args], check=True, capture_output=True, text=True,
                         env=env, cwd=tempfile.gettempdir())
    return out.stderr.strip().splitlines()[-1].removeprefix("loaded: ")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--before", type=Path, help="another checkout to time the same command from")
    opts = parser.parse_args()
    cli = shutil.which("tactile-studio") or sys.exit("tactile-studio is not on PATH (pip install -e .)")
    with tempfile.TemporaryDirectory() as tmp, FakeGrbl(Path(tmp) / "ttyGRBL") as board:
        rig = Path(tmp) / "rig.toml"
        rig.write_text(f'[stage]\nkind = "grbl"\nport = "{board.port}"\nboot_wait_s = 0.0\n'
                       '[sensor]\nkind = "camera"\ndevice = 97\n')
        here = {**os.environ, "PYTHONPATH": str(ROOT)}
        stage = ["stage", "--rig", str(rig), "status"]
        commands = {"tactile-studio stage --rig rig.toml status": ([cli, *stage], here),
                    'python -c "import numpy, serial"': ([sys.executable, "-c", "import numpy, serial"], here),
                    "tactile-studio stage --help (the parser only)": ([cli, "stage", "--help"], here),
                    'python -c "pass"': ([sys.executable, "-c", "pass"], here)}
        if opts.before:
            before = {**os.environ, "PYTHONPATH": str(opts.before.resolve())}
            commands["stage status, from --before"] = ([cli, *stage], before)
            commands["stage --help, from --before"] = ([cli, "stage", "--help"], before)
        times: dict[str, list[float]] = {name: [] for name in commands}
        for _ in range(opts.runs):
            for name, (command, env) in commands.items():
                times[name].append(timed(command, env))
        print(f"{opts.runs} runs each, interleaved, on {os.cpu_count()} cores (wall time of a fresh process)")
        for name, values in times.items():
            print(f"  {name:46s} median {1000 * statistics.median(values):4.0f} ms "
                  f"(min {1000 * min(values):.0f}, max {1000 * max(values):.0f})")
        print(f"  stage status loads: {loaded(stage, here)}")
        if opts.before:
            print(f"  from --before it loads: {loaded(stage, before)}")


if __name__ == "__main__":
    main()
