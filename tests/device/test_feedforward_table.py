"""The device's feedforward tables (studio/device/deploy.py feedforward_table): the optimal one
is the nominal optimal feedforward of the design model, delayed into a table (it was refused with
a TypeError before), checked against the optimiser called directly."""

import tomllib

import numpy as np

from studio.device.deploy import feedforward_table
from studio.learning.ilc import applied_table
from studio.problem import parse_problem
from studio.tune.optimal_ff import optimal_feedforward


def test_optimal_table_is_the_design_models_optimum():
    with open("problems/tiny.toml", "rb") as fh:
        data = tomllib.load(fh)
    data["reference"]["duration_s"] = 0.05
    data["truth"] = {"gain_N_per_V": 1.2 * data["plant"]["gain_N_per_V"]}
    p = parse_problem(data, "problems/tiny.toml")
    table = feedforward_table(p, "optimal")
    ref = applied_table(p, optimal_feedforward(p, scenarios=[{}]).u_cmd_V)
    np.testing.assert_array_equal(table, ref)
    assert table.shape == p.time_s().shape and np.all(np.isfinite(table))
