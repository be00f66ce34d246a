"""The task registry: one spec per task, read everywhere; an unknown task is an error."""

import pytest

from tactile_studio.control.centroid import CentroidConfig
from tactile_studio.control.mpc import MPCConfig
from tactile_studio.data.collect import CollectConfig
from tactile_studio.errors import ConfigError
from tactile_studio.model.checkpoint import BUNDLED
from tactile_studio.rig import SIM_TASKS
from tactile_studio.tasks import GENERIC, TASK_NAMES, task_spec


def test_every_simulated_object_has_a_spec_and_a_bundled_model_name():
    assert set(SIM_TASKS) <= set(TASK_NAMES)
    assert set(TASK_NAMES) <= set(BUNDLED)


@pytest.mark.parametrize("task", ["ball", "stick", "die"])
def test_the_layers_read_their_numbers_from_the_spec(task):
    spec = task_spec(task)
    assert CollectConfig().for_task(task).num_actions == spec.episode_actions
    assert MPCConfig().horizon_for(task) == spec.horizon
    assert CentroidConfig.for_task(task, level="bench").step_mm == spec.tuning("bench").step_mm


def test_the_authors_numbers():
    assert [task_spec(t).episode_actions for t in ("ball", "stick", "die")] == [15, 15, 18]
    assert [task_spec(t).context for t in ("ball", "stick", "die")] == [2, 2, 3]
    assert task_spec("die").metric == "face" and task_spec("ball").metric == "l2"


def test_an_unknown_task_is_an_error_and_no_task_is_generic():
    for use in (task_spec, lambda t: CollectConfig().for_task(t), lambda t: MPCConfig().horizon_for(t)):
        with pytest.raises(ConfigError, match="unknown task 'marble'; the tasks are ball, stick, die"):
            use("marble")
    assert task_spec(None) is GENERIC
    assert CollectConfig().for_task(None).num_actions == GENERIC.episode_actions
    with pytest.raises(ConfigError, match="no centroid tuning"):
        task_spec("ball").tuning("cartoon")
