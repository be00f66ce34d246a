"""The CLI starts light: building the parser loads no numpy, OpenCV, torch or MuJoCo, and
``tactile-studio stage status`` on a GRBL rig.toml loads only what the driver needs (numpy,
pyserial). Checked in fresh processes; how long it takes is benchmarks/cli_startup.py's."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tactile_studio.cli import build_parser
from tests.fakes.grbl_device import FakeGrbl

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "cv2", "torch", "mujoco", "viser", "serial", "scipy")


def loaded_after(code: str, tmp_path: Path) -> set[str]:
    """The heavy modules a fresh interpreter holds after running ``code`` (run outside the repo,
    so that PYTHONPATH, not the working directory, decides which tactile_studio it imports)."""
    script = f"{code}\nimport sys\nprint('loaded:', *(m for m in {HEAVY!r} if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(REPO), "MUJOCO_GL": "disable"})
    assert done.returncode == 0, done.stderr
    return set(done.stdout.strip().splitlines()[-1].split()[1:])


def test_building_the_parser_loads_nothing_heavy(tmp_path):
    assert loaded_after("from tactile_studio.cli import build_parser\nbuild_parser()", tmp_path) == set()


def test_stage_status_on_a_grbl_rig_loads_only_what_the_driver_needs(tmp_path):
    with FakeGrbl(tmp_path / "ttyGRBL") as device:
        rig = tmp_path / "rig.toml"
        rig.write_text(f'[stage]\nkind = "grbl"\nport = "{device.port}"\nboot_wait_s = 0.0\n'
                       '[sensor]\nkind = "camera"\ndevice = 97\n')
        code = f"from tactile_studio.cli import main\nassert main(['stage', '--rig', {str(rig)!r}, 'status']) == 0"
        assert loaded_after(code, tmp_path) == {"numpy", "serial"}


def test_choices_loaded_on_use_still_check_and_list(capsys):
    parser = build_parser()
    args = parser.parse_args(["mpc", "--goal", "g.png", "--controller", "oracle"])
    assert args.controller == "oracle"
    with pytest.raises(SystemExit):
        parser.parse_args(["mpc", "--goal", "g.png", "--controller", "mcp"])
    assert "invalid choice: 'mcp' (choose from 'mpc', 'mpc_plus', 'centroid', 'centroid_p', 'oracle')" in \
        capsys.readouterr().err
