"""Scenario sets on a local Dask cluster (loopback) give the in-process numbers."""

import pytest

from studio.simulate import control_context
from studio.tune.executor import DaskExecutor, InProcessExecutor, make_executor


def test_make_executor_default_is_in_process():
    assert isinstance(make_executor(), InProcessExecutor)
    assert isinstance(make_executor(workers=2), DaskExecutor)


@pytest.mark.slow
def test_local_dask_cluster_matches_in_process(small_problem):
    pytest.importorskip("dask.distributed")
    from studio.controllers.registry import make_controller

    ctrl = make_controller("static-inverse", control_context(small_problem))
    scenarios = small_problem.scenarios()
    local = InProcessExecutor().evaluate(small_problem, ctrl, scenarios)
    ex = DaskExecutor(workers=2, chunk=2)
    try:
        remote = ex.evaluate(small_problem, ctrl, scenarios)
    finally:
        ex.close()
    assert len(remote["rms_m"]) == len(scenarios)
    assert remote["rms_m"] == local["rms_m"]
    assert remote["pp_m"] == local["pp_m"]
    assert remote["u_min_V"] == local["u_min_V"] and remote["u_max_V"] == local["u_max_V"]
