"""The benchmark's outcomes pinned: a 2-episode centroid bench per task on the bench level.

The numbers were recorded after issue 16 made a run's first press go as deep as data
collection's (0.3-1.0 mm past contact; before, the run's 0.5 mm action bound clipped it), with
`run_task(BenchConfig(task=T, level="bench", episodes=2, seed=0, controllers=("centroid",)))`
(the same with `workers=2`), so a change that moves any of them changed behaviour. Before
that change the same code had reproduced, unchanged, the numbers recorded before issue 15's
refactor. The MPC rows need the bundled models and ~2 minutes, too slow for this suite.
"""

import pytest

from tactile_studio.bench.table1 import BenchConfig, run_task

PINNED = {  # task: [(final centroid L2 mm, final image MSE, die success, final die face)] for episodes 0, 1
    "ball": [(0.12005391002981675, 0.0001057736207227989, None, None),
             (0.038377794507241075, 7.478593970267845e-05, None, None)],
    "stick": [(0.7910732330636849, 0.0017984402366611131, None, None),
              (0.9754552337216817, 0.001492242900700585, None, None)],
    "die": [(1.2173129609697222, 0.00196451551753599, False, 20),
            (0.6481174472215094, 0.002099581424345337, False, 20)],
}


@pytest.mark.parametrize("task", sorted(PINNED))
def test_the_centroid_baseline_reproduces_its_recorded_outcomes(task):
    result = run_task(BenchConfig(task=task, level="bench", episodes=2, seed=0, controllers=("centroid",),
                                  save_runs=False), None, None)
    got = [(e["l2_mm"], e["mse"], e["success"], e["final_face"]) for e in result["controllers"]["centroid"]["episodes"]]
    assert got == PINNED[task]
