"""The voltage table as a set-point path (studio/controllers/table.py) and its channel through
the closed loop (studio/simulate.py): checked against the inverse-model runs it replays."""

import numpy as np
import pytest

from studio.controllers.registry import build_controller
from studio.controllers.registry import TABLE_HOSTS, with_table_feedforward
from studio.controllers.table import TableFeedForward, table_samples
from studio.errors import DesignError
from studio.problem import load_problem
from studio.simulate import control_context, simulate


@pytest.fixture(scope="module")
def scan():
    return load_problem("problems/scan.toml")


def test_table_replays_the_inverse_feedforward_bit_for_bit(scan):
    ff = simulate(scan, build_controller(scan, "ff"), converge=False)
    tab = table_samples(ff.u_V[0], scan.sensor.delay_samples)
    res = simulate(scan, TableFeedForward(control_context(scan)), table_V=tab, converge=False)
    # the ff's applied voltage is already quantised and clipped: replaying it is exact
    np.testing.assert_array_equal(res.u_V, ff.u_V)
    np.testing.assert_array_equal(res.x_m, ff.x_m)


def test_per_scenario_tables_equal_separate_runs(scan):
    sc = scan.scenarios()[:3]
    n = len(scan.time_s())
    rng = np.random.default_rng(1)
    tabs = 30 + rng.uniform(-5, 5, size=(len(sc), n))
    ctrl = TableFeedForward(control_context(scan))
    both = simulate(scan, ctrl, scenarios=sc, table_V=tabs, converge=False)
    for i, s in enumerate(sc):
        one = simulate(scan, ctrl, scenarios=[s], table_V=tabs[i], converge=False)
        np.testing.assert_array_equal(both.x_m[i], one.x_m[0])


def test_table_in_a_feedback_slot_adds_the_feedback_of_the_plain_controller(scan):
    """ff-pid with a table: every command is the table's voltage plus what the plain PID (no
    feedforward) computes from the same reference and measurements, stepped here by hand."""
    ctx = control_context(scan)
    pid = build_controller(scan, "pid")
    params = dict(pid.params, kp_V_per_m=2e5, ti_s=2e-4, td_s=0.0)
    pid = build_controller(scan, "pid", params)
    n = len(scan.time_s())
    tab = 30 + 5 * np.sin(np.linspace(0, 6, n))
    host = with_table_feedforward("ff-pid", ctx, params)
    assert host.n_reference == 2 and host.name == "ff-pid-table"
    res = simulate(scan, host, table_V=tab, converge=False)
    f, s, pv = pid.function(), pid.init(), pid.param_vector()
    expect = np.empty(n)
    for k in range(n):
        u, s = f(s, res.r_m[k], res.y_m[0, k], pv)
        expect[k] = float(u)
    # the plain PID saturates its own output; with the table the sum is saturated (never here)
    assert np.all((tab + expect > ctx.u_min_V) & (tab + expect < ctx.u_max_V))
    np.testing.assert_allclose(res.u_cmd_V[0], tab + expect, rtol=0, atol=1e-9)


def test_hosts_and_refusals(scan):
    ctx = control_context(scan)
    for name in TABLE_HOSTS:
        c = with_table_feedforward(name, ctx)
        assert c.n_reference == 2
    with pytest.raises(DesignError, match="no set-point path"):
        with_table_feedforward("mimc", ctx)
    with pytest.raises(ValueError, match="needs its voltage table"):
        simulate(scan, TableFeedForward(ctx), converge=False)


def test_table_samples_shift_by_the_delay():
    u = np.arange(6.0)
    np.testing.assert_array_equal(table_samples(u, 2), [2, 3, 4, 5, 5, 5])
    np.testing.assert_array_equal(table_samples(u, 0), u)
