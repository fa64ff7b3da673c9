"""The repetitive and the damping controllers generate, compile and match their Python step."""

from __future__ import annotations

import numpy as np
import pytest

from studio.codegen.export import export_controller
from studio.codegen.verify import compare_open_loop, default_inputs


@pytest.fixture(scope="module")
def designed(scan_problem):
    from studio.controllers.damping import DampedTracking
    from studio.controllers.repetitive import RepetitiveController
    from studio.simulate import control_context

    ctx = control_context(scan_problem)
    return {"rc": RepetitiveController(ctx, period_s=scan_problem.reference_period_s()),
            "damped": DampedTracking(ctx)}


@pytest.fixture(scope="module")
def scan_problem():
    from pathlib import Path

    from studio.problem import load_problem

    return load_problem(Path(__file__).resolve().parents[2] / "problems" / "scan.toml")


@pytest.mark.parametrize("prec", ["double", "float"])
@pytest.mark.parametrize("name", ["rc", "damped"])
def test_generated_c_matches_the_step(designed, tmp_path, name, prec):
    ctrl = designed[name]
    ctx = ctrl.context
    ex = export_controller(ctrl.function(), ctrl.param_vector(), ctrl.init(), f"{name}_{prec[0]}",
                           tmp_path / name, prec, ctx.u_min_V, ctx.u_max_V,
                           description=f"{ctrl.name} on the scan stage", Ts_s=ctx.Ts_s)
    # more steps than one period, so the delay line's output is exercised
    r, y = default_inputs(n_steps=600, amplitude_m=6e-6, seed=2)
    r, y = r + 6e-6, y + 6e-6
    cmp = compare_open_loop(ex, r, y)
    assert cmp.passed, cmp.to_dict()
    assert np.all(np.isfinite(cmp.u_c_V))
