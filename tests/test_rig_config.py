"""rig.toml: validation that names the key, building rigs, and open_rig("rig.toml")."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tactile_studio.errors import ConfigError, ContactLimitError, DeviceNotConnectedError, RigSpecError
from tactile_studio.rig import Limits, open_rig
from tactile_studio.rig import config as rig_config
from tactile_studio.rig.camera import CameraConfig
from tactile_studio.rig.config import SimSensorConfig, load_rig_config
from tactile_studio.rig.grbl import GrblConfig, GrblStage
from tactile_studio.rig.guard import GuardedStage
from tactile_studio.rig.guard_config import GuardConfig
from tactile_studio.rig.rig_build import SimFollowerSensor
from tests import rig_files
from tests.fakes import make_video
from tests.rig_files import FAST_STAGE, write

device = rig_files.device  # the fixtures rig.toml tests share (tests/rig_files.py)
fake_sim = rig_files.fake_sim

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "rig.example.toml"


def test_the_shipped_example_validates():
    cfg = load_rig_config(EXAMPLE)
    assert isinstance(cfg.stage, GrblConfig) and cfg.stage.port == "/dev/ttyUSB0"
    assert cfg.stage.limits == Limits((-150.0, -50.0), (-150.0, -50.0), (-25.0, 0.0))
    assert isinstance(cfg.sensor, CameraConfig) and cfg.sensor.device == 0
    assert cfg.sensor.warp_size == (240, 320) and cfg.guard.max_deviation == 60.0
    assert cfg.task == "ball"


def test_minimal_file(tmp_path):
    cfg = load_rig_config(write(tmp_path, '[stage]\nkind = "grbl"\nport = "COM3"\n[sensor]\nkind = "camera"\n'))
    assert cfg.stage.limits is None and cfg.stage.baud == 115200
    assert cfg.guard == GuardConfig()  # the contact guard is on unless the file turns it off


def test_the_guard_is_off_only_when_the_file_says_so(tmp_path):
    base = '[stage]\nkind = "grbl"\nport = "COM3"\n[sensor]\nkind = "camera"\n'
    assert load_rig_config(write(tmp_path, base + "[guard]\nenabled = false\n")).guard is None
    assert load_rig_config(write(tmp_path, base + "[guard]\nenabled = true\n")).guard == GuardConfig()
    assert load_rig_config(write(tmp_path, base + "[guard]\nmax_deviation = 40.0\n")).guard.max_deviation == 40.0


@pytest.mark.parametrize(
    "text, key",
    [
        ('[stage]\nkind = "grbl"\nport = "x"\nfeed = 3\n[sensor]\nkind = "camera"\n', "stage.feed"),
        ('[stage]\nkind = "grbl"\nport = "x"\nfeed_mm_min = "fast"\n[sensor]\nkind = "camera"\n',
         "stage.feed_mm_min"),
        ('[stage]\nkind = "grbl"\nport = "x"\n[stage.limits]\nx_mm = [10, -10]\ny_mm = [0, 1]\nz_mm = [0, 1]\n'
         '[sensor]\nkind = "camera"\n', "stage.limits.x_mm is inverted"),
        ('[stage]\nkind = "grbl"\nport = "x"\n[stage.limits]\nx_mm = [0, 1]\n[sensor]\nkind = "camera"\n',
         "y_mm, z_mm"),
        ('[stage]\nkind = "grbl"\n[sensor]\nkind = "camera"\n', "stage.port is required"),
        ('[stage]\nkind = "grbl"\nport = 3\n[sensor]\nkind = "camera"\n', "stage.port"),
        ('[stage]\nkind = "marlin"\nport = "x"\n[sensor]\nkind = "camera"\n', "stage.kind"),
        ('[stage]\nkind = "grbl"\nport = "x"\nbaud = 115200.5\n[sensor]\nkind = "camera"\n', "stage.baud"),
        ('[stage]\nkind = "grbl"\nport = "x"\n[sensor]\nkind = "camera"\ndevice = true\n', "sensor.device"),
        ('[stage]\nkind = "grbl"\nport = "x"\n[sensor]\nkind = "camera"\ncrop_fraction = 0.7\n', "crop_fraction"),
        ('[stage]\nkind = "grbl"\nport = "x"\n[sensor]\nkind = "sim"\n', "task is required"),
        ('[stage]\nkind = "grbl"\nport = "x"\n[sensor]\nkind = "camera"\n[guard]\nstep = 1\n', "guard.step"),
        ('[stage]\nkind = "grbl"\nport = "x"\n[sensor]\nkind = "camera"\n[guard]\nmax_deviation = -1\n',
         "max_deviation"),
        ('task = "cube"\n[stage]\nkind = "sim"\n[sensor]\nkind = "sim"\n', "task must be one of"),
        ('[stage]\nkind = "grbl"\nport = "x"\n', "[sensor] table is required"),
        ('stages = 1\n[stage]\nkind = "sim"\n[sensor]\nkind = "sim"\n', "did you mean 'stage'"),
        ('[stage\nkind = "sim"\n', "not valid TOML"),
    ],
)
def test_invalid_files_name_the_key(tmp_path, text, key):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_rig_config(path)
    assert key in str(info.value) and path in str(info.value)


def test_open_rig_spec_routing(tmp_path):
    with pytest.raises(RigSpecError, match="path/to/rig.toml"):
        open_rig("gantry")
    with pytest.raises(RigSpecError, match="does not exist"):
        open_rig(str(tmp_path / "missing.toml"))
    with pytest.raises(ConfigError, match="stage.port"):
        open_rig(write(tmp_path, '[stage]\nkind = "grbl"\n[sensor]\nkind = "camera"\n'))


def test_open_real_rig_from_toml(tmp_path, device):
    video = make_video(tmp_path / "gel.avi")
    path = write(tmp_path, f'task = "die"\n[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
                           f'[sensor]\nkind = "camera"\ndevice = "{video}"\n[guard]\nmax_deviation = 250.0\n')
    with open_rig(path) as rig:
        assert rig.task == "die" and isinstance(rig.stage, GuardedStage) and rig.start_mm is None
        assert isinstance(rig.stage.stage, GrblStage) and rig.sensor.native_size == (120, 160)
        rig.stage.move_by(-1.0, 0.0, -0.5)
        np.testing.assert_allclose(rig.stage.position_mm, [-1, 0, -0.5], atol=1e-3)
    assert device.jogs_started >= 1


def test_sensor_that_fails_to_open_closes_the_stage_and_moves_nothing(tmp_path, device):
    path = write(tmp_path, f'[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
                           f'[sensor]\nkind = "camera"\ndevice = 97\n')
    with pytest.raises(DeviceNotConnectedError, match="did not open"):
        open_rig(path)
    assert device.jogs_started == 0
    assert not [line for line in device.lines if line.startswith("$J")]


def test_sim_sensor_follows_the_real_stage(tmp_path, device, fake_sim):
    path = write(tmp_path, f'task = "stick"\n[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
                           'start_mm = [-1.0, -1.0, -1.0]\n[sensor]\nkind = "sim"\noffset_mm = [2.0, 0.0, 1.0]\n')
    cfg = load_rig_config(path)
    assert cfg.sensor == SimSensorConfig(offset_mm=(2.0, 0.0, 1.0))
    with open_rig(path) as rig:
        sim = fake_sim[0]
        assert isinstance(rig.sensor, SimFollowerSensor) and sim.task == "stick"
        np.testing.assert_allclose(rig.start_mm, [-1, -1, -1])
        rig.stage.move_by(-1.0, -30.0, -2.0)
        frame = rig.sensor.read()
        assert frame.shape == (60, 80, 3)
        # real (-1, -30, -2) + offset (2, 0, 1) = (1, -30, -1), clipped to the sim box y >= -10
        np.testing.assert_allclose(sim.stage.position_mm, [1.0, -10.0, -1.0])
        assert rig.sensor.force_n() == pytest.approx(2.0)  # 1 mm into the fake sim gel
    assert sim.closed


def test_both_parts_sim_use_the_sim_rig_with_a_force_guard(tmp_path, fake_sim):
    path = write(tmp_path, 'task = "ball"\n[stage]\nkind = "sim"\n[sensor]\nkind = "sim"\n'
                           '[guard]\nmax_deviation = 250.0\nmax_force_n = 1.0\nstep_mm = 0.1\n')
    with open_rig(path) as rig:
        assert rig is fake_sim[0] and isinstance(rig.stage, GuardedStage)
        with pytest.raises(ContactLimitError, match="force"):
            rig.stage.move_by(0.0, 0.0, -3.0)
        stage = rig.stage.stage
        assert -0.6 <= min(m[2] for m in stage.moves) <= -0.5 + 1e-9  # 1 N at 0.5 mm: one 0.1 mm sub-step at most
        assert rig.force_n() is None and rig.ground_truth().force_n < 0.75  # then backed off under the limit


def test_guard_keys_for_the_force_sub_steps(tmp_path, fake_sim):
    path = write(tmp_path, 'task = "ball"\n[stage]\nkind = "sim"\n[sensor]\nkind = "sim"\n'
                           '[guard]\nmax_force_n = 6.0\ngel_stiffness_n_per_mm = 3.0\nforce_step_fraction = 0.1\n'
                           'release_fraction = 0.5\n')
    guard = load_rig_config(path).guard
    assert guard.substep_mm == pytest.approx(0.1 * 6.0 / 3.0) and guard.release_force_n == pytest.approx(3.0)
    with pytest.raises(ConfigError, match="force_step_fraction"):
        load_rig_config(write(tmp_path, 'task = "ball"\n[stage]\nkind = "sim"\n[sensor]\nkind = "sim"\n'
                                        '[guard]\nforce_step_fraction = 2.0\n'))


def test_a_negative_camera_index_is_refused_before_opening(tmp_path, device):
    path = write(tmp_path, f'[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
                           '[sensor]\nkind = "camera"\ndevice = -1\n')
    with pytest.raises(ConfigError, match=r"sensor.device = -1 is not a camera: an index is 0 or more") as info:
        open_rig(path)
    assert path in str(info.value) and "/dev/video0" in str(info.value)
    assert device.lines == []  # refused while validating: nothing was opened
    with pytest.raises(ConfigError, match="CameraConfig.device = -2"):
        CameraConfig(device=-2)


def test_a_rig_file_that_is_not_utf8_is_a_config_error(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_bytes('# Kalibrierung f\u00fcr den Tisch\n[stage]\nkind = "sim"\n'.encode("latin-1"))
    with pytest.raises(ConfigError, match=r"not UTF-8 text \(byte 0xfc on line 1\)") as info:
        load_rig_config(path)
    assert str(path) in str(info.value)
    with pytest.raises(ConfigError, match="UTF-8"):
        open_rig(str(path))


def test_real_sim_rig_follower_when_available(tmp_path, device):
    pytest.importorskip("tactile_studio.rig.sim.rig")
    try:
        probe = open_rig("sim:ball")
    except Exception as exc:  # the simulator is being written alongside this work
        pytest.skip(f"sim:ball does not open yet: {exc}")
    probe.close()
    path = write(tmp_path, f'task = "ball"\n[stage]\nkind = "grbl"\nport = "{device.port}"\n{FAST_STAGE}'
                           '[sensor]\nkind = "sim"\n')
    with open_rig(path) as rig:
        frame = rig.sensor.read()
        assert frame.dtype == np.uint8 and frame.shape == (*rig.sensor.native_size, 3)


def test_the_guide_shows_the_shipped_example():
    guide = (EXAMPLE.parent / "real-rig.md").read_text()
    block = guide.split("```toml\n", 1)[1].split("```", 1)[0]
    assert block == EXAMPLE.read_text()
    assert rig_config.parse_rig_config(rig_config.tomllib.loads(block), path="real-rig.md").task == "ball"
