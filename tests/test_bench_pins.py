"""The benchmark's outcomes pinned: a 2-episode centroid bench per task on the bench level.

The numbers were recorded by the code before issue 15's refactor (one controller registry,
one task registry, the runner's cancel, the shared contact protocol; `tactile-studio bench
--task all --episodes 2 --seed 0`), so a change that moves any of them changed behaviour.
The MPC rows of the same run were compared by hand before and after (the note of issue 15):
they need the bundled models and ~2 minutes, too slow for this suite.
"""

import pytest

from tactile_studio.bench.table1 import BenchConfig, run_task

PINNED = {  # task: [(final centroid L2 mm, final image MSE, die success, final die face)] for episodes 0, 1
    "ball": [(0.07296853674036534, 6.52460058097313e-05, None, None),
             (0.044597185936959695, 0.00014120003257294203, None, None)],
    "stick": [(0.7866481163961337, 0.001679824333055662, None, None),
              (2.125941862841969, 0.0011181730317399291, None, None)],
    "die": [(1.1459405163178855, 0.0013201569775513691, False, 20),
            (0.19648129303649015, 0.0017646174414755011, False, 20)],
}


@pytest.mark.parametrize("task", sorted(PINNED))
def test_the_centroid_baseline_reproduces_its_recorded_outcomes(task):
    result = run_task(BenchConfig(task=task, level="bench", episodes=2, seed=0, controllers=("centroid",),
                                  save_runs=False), None, None)
    got = [(e["l2_mm"], e["mse"], e["success"], e["final_face"]) for e in result["controllers"]["centroid"]["episodes"]]
    assert got == PINNED[task]
