"""The simulator's two levels: the spec names the level, and recordings say which level made
them (the levels' recorded behaviour: tests/test_pins.py)."""

from __future__ import annotations

import pytest

from tactile_studio.data.collect import CollectConfig, collect
from tactile_studio.data.episodes import read_meta
from tactile_studio.errors import ConfigError, RigSpecError
from tactile_studio.rig import open_rig, parse_sim_spec, sim_spec
from tactile_studio.rig.sim.bench import DEFAULT_LEVEL, LEVELS


def test_specs_name_the_level_and_bad_ones_say_what_is_valid():
    assert parse_sim_spec("sim:ball") == ("ball", DEFAULT_LEVEL)
    assert parse_sim_spec("sim:die:ideal") == ("die", "ideal")
    assert parse_sim_spec(" sim:stick:bench ") == ("stick", "bench")
    assert parse_sim_spec("rig.toml") is None
    with pytest.raises(RigSpecError, match="valid levels are bench, ideal"):
        open_rig("sim:ball:hard")
    with pytest.raises(RigSpecError, match="TASK one of ball, stick, die"):
        open_rig("sim:cube:bench")
    with pytest.raises(RigSpecError, match="the yielding level became the bench level .* the plate level"):
        open_rig("sim:ball:yielding")  # its former name says what became of it
    for level in LEVELS:
        with open_rig(f"sim:ball:{level}") as rig:
            assert rig.spec == sim_spec("ball", level) == f"sim:ball:{level}"
            assert rig.level == level and (rig.effects is None) == (level == "ideal")
            assert (rig.world.bed is not None) == (level == "bench")  # only the bench level's gel yields


def test_a_dataset_records_the_level_that_made_it_and_resume_refuses_another(tmp_path):
    cfg = CollectConfig(episodes=1, num_actions=2)
    collect("sim:ball:ideal", tmp_path / "d", cfg)
    assert read_meta(tmp_path / "d").rig == "sim:ball:ideal"
    with pytest.raises(Exception, match="sim:ball:ideal"):
        collect("sim:ball:bench", tmp_path / "d", CollectConfig(episodes=2, num_actions=2), resume=True)


def test_a_rig_toml_chooses_the_level_of_its_simulated_parts(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text('task = "ball"\nlevel = "ideal"\n[stage]\nkind = "sim"\n[sensor]\nkind = "sim"\n')
    with open_rig(str(path)) as rig:
        assert rig.spec == "sim:ball:ideal"
    path.write_text('task = "ball"\nlevel = "hard"\n[stage]\nkind = "sim"\n[sensor]\nkind = "sim"\n')
    with pytest.raises(ConfigError, match="level: unknown simulator level 'hard'; valid levels are bench, ideal"):
        open_rig(str(path))
    path.write_text('task = "ball"\nlevel = "yielding"\n[stage]\nkind = "sim"\n[sensor]\nkind = "sim"\n')
    with pytest.raises(ConfigError, match="yielding level became the bench level"):
        open_rig(str(path))
