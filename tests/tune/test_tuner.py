"""Tuning finds what a brute-force search finds, and reports honestly."""

import numpy as np
import pytest

from studio.tune.objective import Scaling, TuningObjective, aggregate
from studio.tune.tuner import tune_factory


@pytest.mark.parametrize("objective", ["worst", "mean"])
def test_gradient_tuning_beats_a_grid_search(small_problem, objective, pi_factory):
    """An independent brute-force grid over both gains: the tuned point is at least as good as the
    best grid point (within 1 %), and far better than the starting point."""
    make = pi_factory(small_problem)
    res = tune_factory(small_problem, make, "pi-test", {}, objective=objective, jit=False,
                       max_iter=60)
    start = make()
    sc = Scaling.from_bounds(start.tunable())
    obj = TuningObjective(small_problem, start, sc, small_problem.scenarios(), jit=False)
    grid = [np.array([a, b]) for a in np.linspace(sc.z_lower[0], sc.z_upper[0], 9)
            for b in np.linspace(sc.z_lower[1], sc.z_upper[1], 9)]
    best_grid = min(aggregate(obj.value(z), objective) for z in grid)
    tuned = aggregate(obj.value(sc.to_z(res.params)), objective)
    assert tuned <= best_grid * 1.01
    assert tuned < aggregate(obj.value(sc.to_z(start.params)), objective)
    # the reported numbers are the exact-quantiser evaluation of the whole horizon
    assert res.worst_rms_m == pytest.approx(max(res.scenario_rms_m))
    assert res.rms_m == res.scenario_rms_m[0]
    assert res.evaluations > 0 and res.history


def test_pso_tuning_is_reproducible(small_problem, pi_factory):
    make = pi_factory(small_problem)
    a = tune_factory(small_problem, make, "pi-test", {}, optimizer="pso", max_iter=4, seed=3,
                     jit=False)
    b = tune_factory(small_problem, make, "pi-test", {}, optimizer="pso", max_iter=4, seed=3,
                     jit=False)
    c = tune_factory(small_problem, make, "pi-test", {}, optimizer="pso", max_iter=4, seed=4,
                     jit=False)
    assert a.params == b.params and a.history == b.history
    # another seed takes another path (both may end on the same bound-constrained optimum)
    assert a.history != c.history
