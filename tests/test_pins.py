"""The recorded behaviour of the simulator and the benchmark (tests/pins.py says what is pinned,
why each tolerance is what it is, and how to re-record after an upgrade)."""

from __future__ import annotations

import pytest

from tactile_studio import provenance
from tactile_studio.rig.sim.bench import BallBench, BenchEffects, DieBench, GelBench, StickBench
from tests import pins

PINNED = pins.load()

PLATE = GelBench(yields=False)
# A 20 % change of one parameter per task and level. On the plate, friction (the ball's is its
# rolling friction on the gel: a rolling ball's path does not depend on its sliding friction
# while it rolls). On the bench level the ball's gel modulus, the stick's cap friction, and for
# the die, whose statistics no 20 % change moves past twice their noise (tests/pins.py), the
# plate's gel instead of the yielding one.
CHANGE = {
    "plate": {
        "ball": BenchEffects(ball=BallBench(gel_rolling_arm_m=1.2e-4), gel=PLATE),  # 1e-4 -> 1.2e-4 m
        "stick": BenchEffects(stick=StickBench(cap_friction=1.0), gel=PLATE),
        "die": BenchEffects(die=DieBench(table_friction=0.72), gel=PLATE),  # the mat 0.6 -> 0.72 (0.5: 18 turned of 20, pin 14 +- 4)
    },
    "bench": {
        "ball": BenchEffects(gel=GelBench(shear_modulus_mpa=0.12)),  # 0.1 -> 0.12 MPa: its mean travel -6 %
        "stick": BenchEffects(stick=StickBench(cap_friction=1.0)),  # 1.2 -> 1.0: its median peak -2.3 %
        "die": BenchEffects(gel=PLATE),
    },
}


def test_the_pins_say_what_they_were_recorded_with():
    env = PINNED["environment"]
    assert set(provenance.PACKAGES) <= set(env["versions"]) and env["cpu"]["simd"]
    assert env["versions"]["mujoco"] in provenance.describe(env)
    other = {"versions": {**env["versions"], "mujoco": "9.9.9"}, "cpu": {**env["cpu"], "simd": ["sse2"]}}
    said = provenance.differences(env, other)
    assert any("mujoco 9.9.9" in d for d in said) and any("SIMD flags" in d for d in said)
    assert provenance.differences(env, env) == []


@pytest.mark.parametrize("task", pins.TASKS)
def test_the_ideal_level_records_its_episodes_bit_for_bit_where_the_floats_are_the_same(task):
    differs = provenance.differences(PINNED["environment"], provenance.environment())
    if differs:
        pytest.skip("bit for bit holds only for the recorded versions on the recorded instruction set; "
                    "here: " + "; ".join(differs) + " (the tolerant pins still run)")
    assert pins.ideal_digests(task) == PINNED["ideal"][task]


@pytest.mark.parametrize("level", pins.LEVELS)
@pytest.mark.parametrize("task", pins.TASKS)
def test_the_physics_holds_its_pins(task, level):
    assert pins.violations(pins.rig_probe(task, level), PINNED["rig"][f"{task}:{level}"]) == []


@pytest.mark.parametrize("task", pins.TASKS)
def test_the_benchmark_outcomes_hold_their_pins(task):
    assert pins.violations(pins.bench_probe(task), PINNED["bench"][task]) == []


@pytest.mark.parametrize("level", CHANGE)
@pytest.mark.parametrize("task", pins.TASKS)
def test_the_physics_pins_pass_float_noise_and_catch_a_change(task, level):
    pinned = PINNED["rig"][f"{task}:{level}"]
    with pins.float_noise(seed=7):  # a realisation the recording never saw
        assert pins.violations(pins.rig_probe(task, level), pinned) == []
    assert pins.violations(pins.rig_probe(task, level, effects=CHANGE[level][task]), pinned) != []


@pytest.mark.parametrize("task", pins.TASKS)
def test_the_benchmark_pins_pass_float_noise(task):
    with pins.float_noise(seed=7):
        assert pins.violations(pins.bench_probe(task), PINNED["bench"][task]) == []


@pytest.mark.parametrize("task", pins.TASKS)
def test_the_benchmark_pins_catch_a_change_of_the_controller_or_the_die_mat(task):
    # The servo absorbs a 20 % friction change on the ball and the stick (their means move 3-4 %:
    # the physics pins above catch it); the die's counts move with its mat's friction.
    if task == "die":
        got = pins.bench_probe(task, effects=BenchEffects(die=DieBench(table_friction=0.7), gel=PLATE))
    else:
        got = pins.bench_probe(task, centroid_scale=0.8)
    assert pins.violations(got, PINNED["bench"][task]) != []
