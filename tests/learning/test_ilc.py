"""Iterative learning control (studio/learning/ilc.py, lifted.py), checked against CasADi's own
Jacobian, dense linear algebra and an open-loop replay of the written voltages."""

import json
import tomllib

import casadi as ca
import numpy as np
import pytest

from studio.controllers.registry import with_table_feedforward
from studio.learning.ilc import (ILCDesign, _contraction, causal_floor_rms_m, design_ilc,
                                 learning_filter,
                                 q_filter_matrix, run_ilc)
from studio.learning.trial_files import write_trials
from studio.learning.lifted import lifted_jacobian, relative_delay
from studio.problem import parse_problem
from studio.simulate import (ClosedLoop, IOChain, control_context, noise_sequences,
                             reference_for_controller, simulate)


def _scan(duration_s=0.01, scenarios=True):
    with open("problems/scan.toml", "rb") as fh:
        data = tomllib.load(fh)
    data["reference"]["duration_s"] = duration_s
    if not scenarios:
        data.pop("variation")
    return parse_problem(data, "problems/scan.toml")


@pytest.fixture(scope="module")
def scan():
    return _scan()


def test_lifted_jacobian_equals_casadi_jacobian_of_the_horizon(scan):
    host = with_table_feedforward("ff-pid", control_context(scan),
                                  {"kp_V_per_m": 2e5, "ti_s": 2e-4, "td_s": 0.0})
    io = IOChain.from_problem(scan)
    plant = scan.plant()
    loop = ClosedLoop(plant, host, io, scan.Ts_s, quantize="dither")
    n = 120
    t = scan.time_s()[:n]
    rc = reference_for_controller(scan, host, t)
    noise, dither = noise_sequences(n, io, 3)
    v = 20 + 10 * np.sin(np.linspace(0, 3, n))
    r_in = np.vstack([rc, v])
    pp, pc = plant.param_vector({"T_N_per_V": 10.2}), host.param_vector()
    w, _ = loop.run(r_in, noise, dither, pp, pc)
    J = lifted_jacobian(loop, w[0], r_in, noise, dither, pp, pc)
    F = loop.horizon_function(n)
    V = ca.MX.sym("v", 1, n)
    out = F(loop.initial_state(), ca.vertcat(ca.DM(rc).T, V), ca.DM(noise).T, ca.DM(dither),
            ca.DM(pp), ca.DM(pc))[1]
    ref = np.array(ca.Function("j", [V], [ca.jacobian(out[0, :], V)])(v))
    np.testing.assert_allclose(J, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    assert relative_delay(J) == 2   # one sample of computation delay, then the hold


def test_contraction_estimate_equals_the_dense_norm():
    rng = np.random.default_rng(0)
    n = 80
    J = np.tril(rng.standard_normal((n, n))) + 5 * np.eye(n)
    Js = J * 1.04 + 0.01 * np.tril(rng.standard_normal((n, n)))
    L = learning_filter(J, 1e-4)
    Q = q_filter_matrix(n, 0.5)
    dense = np.linalg.norm(Q @ (np.eye(n) - 0.7 * L @ Js), 2)
    assert _contraction(Q, 0.7, L, Js) == pytest.approx(dense, rel=1e-5)


def test_q_filter_is_zero_phase_low_pass():
    n = 400
    Q = q_filter_matrix(n, 0.2)
    k = np.arange(n)
    slow, fast = np.sin(2 * np.pi * 0.01 * k), np.sin(2 * np.pi * 0.45 * k)
    mid = slice(50, 350)
    np.testing.assert_allclose((Q @ slow)[mid], slow[mid], atol=2e-3)   # no lag, no loss
    assert np.max(np.abs((Q @ fast)[mid])) < 1e-2
    # a robustness filter amplifies nothing: symmetric, 2-norm at most 1 (every cutoff tried)
    for c in (0.8, 0.6, 0.4, 0.25):
        Qc = q_filter_matrix(n, c)
        np.testing.assert_allclose(Qc, Qc.T, atol=1e-15)
        assert np.linalg.norm(Qc, 2) <= 1 + 1e-12


def test_design_is_monotonic_on_every_scenario_and_learning_converges(scan, tmp_path):
    sc = scan.scenarios()
    sc = [sc[0], sc[1], sc[-1]]
    res = run_ilc(scan, "ff", trials=4, scenarios=sc)
    d = res.design
    assert max(d.contraction) < 1
    # every trial lowers the worst error down to the causal floor: the stage starts at rest and
    # the first command moves it only from sample `shift` on, so x = 0 before that whatever the
    # table (the reference rises from t = 0)
    worst = res.rms_m.max(axis=1)
    r = res.last.r_m
    floor = np.sqrt(np.sum(r[:d.shift] ** 2) / r.size)
    assert causal_floor_rms_m(r, d.shift) == pytest.approx(floor, rel=1e-15)
    assert d.shift == 2 and worst[0] > 2 * floor
    assert floor <= worst[-1] < 1.1 * floor
    # the written trials re-derive: the applied voltage replayed open loop gives x, and x - r
    # gives the RMS of scenarios.json
    write_trials(tmp_path / "ilc", res, scan)
    doc = json.loads((tmp_path / "ilc" / "scenarios.json").read_text())
    from studio.controllers.open_loop import OpenLoopVoltage
    from studio.outputs import read_csv

    for i, s in enumerate(sc):
        rows = read_csv(tmp_path / "ilc" / f"{i}.csv")
        e = rows["x_m"] - rows["r_m"]
        assert np.sqrt(np.mean(e ** 2)) == pytest.approx(doc["scenarios"][i]["rms_m"], rel=1e-12)
        # the reachable RMS: the same error from sample `shift` on, and before it x is exactly 0
        reach = doc["scenarios"][i]["reachable_rms_m_per_trial"]
        assert doc["reachable_from_sample"] == d.shift and len(reach) == 5
        assert np.sqrt(np.mean(e[d.shift:] ** 2)) == pytest.approx(reach[-1], rel=1e-12)
        assert np.all(rows["x_m"][:d.shift] == 0.0)
        assert reach[-1] < 0.5 * res.rms_m[-1, i]   # the floor dominates the whole horizon
        io = IOChain.direct()
        rep = simulate(scan, OpenLoopVoltage(control_context(scan, io)), io=io,
                       r_ctrl=rows["u_V"], scenarios=[s])
        # to the converged simulation's accuracy ([simulation] tolerance_m, RMS)
        d_m = rep.x_m[0] - rows["x_m"]
        assert np.sqrt(np.mean(d_m ** 2)) < 2 * scan.simulation.tolerance_m


def test_fixed_design_and_refusals(scan):
    from studio.errors import DesignError

    d = ILCDesign(gain=0.5, q_cutoff=None, q_cutoff_Hz=None, rho_rel=1e-4, shift=2)
    res = run_ilc(scan, "ff", trials=2, scenarios=[{}], design=d)
    assert res.rms_m.shape == (3, 1) and res.rms_m[2, 0] < res.rms_m[0, 0]
    with pytest.raises(DesignError, match="no set-point path"):
        run_ilc(scan, "mimc", trials=1)
    with pytest.raises(DesignError, match="trials"):
        run_ilc(scan, "ff", trials=0)


def _short_scan_file(tmp_path):
    """problems/scan.toml shortened to 4 ms and one varied parameter, as a file."""
    text = open("problems/scan.toml", encoding="utf-8").read()
    text = text.replace("duration_s = 0.05\n", "duration_s = 0.004\n").replace(
        'parameters = ["gain_N_per_V", "stiffness_N_per_m", "b1_N_per_m"]',
        'parameters = ["gain_N_per_V"]')
    assert "duration_s = 0.004" in text
    prob = tmp_path / "short.toml"
    prob.write_text(text, encoding="utf-8")
    return prob


def test_cli_tune_ilc_writes_trials_and_refuses_to_overwrite(tmp_path, capsys):
    from studio.cli import main

    prob = _short_scan_file(tmp_path)
    out = tmp_path / "trials"
    assert main(["tune", "ilc", "--problem", str(prob), "--trials", "2", "--out", str(out),
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["trials"] == 2 and len(doc["rms_m_per_trial"]) == 3
    saved = json.loads((out / "scenarios.json").read_text())
    assert [s["overrides"] for s in saved["scenarios"]] == doc["scenarios"]
    before = (out / "0.csv").read_bytes()
    assert main(["tune", "ilc", "--problem", str(prob), "--trials", "1", "--out", str(out)]) != 0
    assert (out / "0.csv").read_bytes() == before


def test_cli_tune_ilc_writes_the_nominal_table_as_a_wave_table_file(tmp_path, capsys):
    from studio.cli import main
    from studio.controllers.table_file import load_table_file
    from studio.outputs import read_csv
    from studio.problem import load_problem

    prob = _short_scan_file(tmp_path)
    out = tmp_path / "trials"
    assert main(["tune", "ilc", "--problem", str(prob), "--trials", "1", "--out", str(out)]) == 0
    problem = load_problem(prob)
    doc = load_table_file(out / "table.json", problem)
    tables = read_csv(out / "tables.csv")
    assert doc["source"] == "ilc" and doc["base"] == "ff"
    assert doc["period_s"] == problem.Ts_s and doc["n_points"] == len(problem.time_s())
    assert np.array_equal(doc["table_V"], np.asarray(tables["v0_V"]))
    assert len(doc["result"]["rms_m_per_trial"]) == 2
    listed = (out / ".studio-files").read_text().splitlines()
    assert "table.json" in listed and "tables.csv" in listed


def test_an_unstable_feedback_under_the_table_is_refused_with_its_diagnosis(tmp_path, capsys):
    """ff-pid's default gains (the thesis stage's, 10 kHz) do not stabilise the scan stage (its
    7.7 kHz resonance at 25 kHz): the linearisation along the first trial overflows.  That used
    to reach the design as a NaN lifted matrix, whose relative delay came out as the whole trial
    (every comparison with NaN is false), and ended in scipy building a 0 x 0 Q filter."""
    from studio.cli import main
    from studio.errors import DesignError

    short = _scan(0.004, scenarios=False)
    with pytest.raises(DesignError, match=r"ff-pid under the table diverges.*unstable"):
        run_ilc(short, "ff-pid", trials=1)
    with pytest.raises(ValueError, match="not finite"):
        relative_delay(np.full((4, 4), np.nan))
    prob = _short_scan_file(tmp_path)
    assert main(["tune", "ilc", "--problem", str(prob), "--trials", "1", "--base", "ff-pid"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "diverges" in err[0] and "Traceback" not in err[0]
