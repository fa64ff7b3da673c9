"""Tests of studio.simulate: scenarios at once, the I/O chain, the row-k convention.

The thesis problem is shortened to a few hundred samples; the chain's effects (DAC and ADC
steps, clips, one sample of delay, noise) are checked on the arrays the simulation returns.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from studio.controllers.open_loop import OpenLoopVoltage, StaticInverse
from studio.problem import load_problem
from studio.simulate import ClosedLoop, IOChain, SimResult, control_context, simulate

ROOT = Path(__file__).resolve().parents[1]


def short(problem, duration_s):
    return dataclasses.replace(problem, reference=dataclasses.replace(problem.reference,
                                                                      duration_s=duration_s))


@pytest.fixture(scope="module")
def thesis():
    return load_problem(ROOT / "problems" / "thesis.toml")


@pytest.fixture(scope="module")
def thesis_short(thesis):
    return short(thesis, 0.05)  # 501 samples at 10 kHz


def voltage_run(problem, u, io):
    ctrl = OpenLoopVoltage(control_context(problem, io))
    t = np.arange(len(u)) * problem.Ts_s
    return simulate(problem, ctrl, io=io, r_ctrl=np.asarray(u, float), t_s=t)


# -- scenarios ----------------------------------------------------------------------------------

def test_scenarios_at_once_match_one_by_one(thesis_short):
    scen = thesis_short.scenarios()
    assert len(scen) == 9
    together = simulate(thesis_short, scenarios=scen)
    assert together.x_m.shape == (9, thesis_short.time_s().size)
    for i, s in enumerate(scen):
        alone = simulate(thesis_short, scenarios=[s])
        np.testing.assert_allclose(together.x_m[i], alone.x_m[0], rtol=1e-13, atol=1e-20)
        np.testing.assert_array_equal(together.u_V[i], alone.u_V[0])
        np.testing.assert_array_equal(together.y_m[i], alone.y_m[0])
        assert together.scenario(i).scenarios == [s]
    # the variations do change the response (stiffness -2 % moves the stage by ~2 %)
    spread = np.ptp(together.x_m[:, -1]) / abs(together.x_m[0, -1])
    assert 0.02 < spread < 0.1


# -- the I/O chain ---------------------------------------------------------------------------

def test_dac_quantisation_and_voltage_clip(thesis_short):
    """16-bit DAC over +-10 V behind a x10 amplifier: steps of 20 V / 2^16 * 10 at the actuator;
    a command above 100 V is clipped by the DAC range (10 V * 10), below -20 V by the amplifier."""
    io = IOChain.from_problem(thesis_short)
    lsb_act = io.amplifier_gain * io.dac_lsb_V
    assert lsb_act == pytest.approx(10 * 20.0 / 2 ** 16)
    n = 200
    u_cmd = np.linspace(-50.0, 150.0, n)
    res = voltage_run(thesis_short, u_cmd, io)
    u = res.u_V[0]
    # one sample of computation delay: the command of sample k is applied from sample k + 1
    assert u[0] == 0.0
    applied_cmd = np.clip(u_cmd[:-1], -20.0, 100.0)
    np.testing.assert_allclose(u[1:], applied_cmd, rtol=0, atol=0.5 * lsb_act + 1e-12)
    inside = (u > -20.0) & (u < 100.0)  # the amplifier's clip is not on the DAC's grid
    assert inside.sum() > 100
    steps = u[inside] / lsb_act
    np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-9)
    assert u.min() == pytest.approx(-20.0) and u.max() == pytest.approx(100.0, abs=lsb_act)
    assert np.all(u >= -20.0) and np.all(u <= 100.0)
    np.testing.assert_array_equal(res.u_cmd_V[0], u_cmd)  # the command is reported unclipped


def test_adc_quantisation_range_and_noise(thesis):
    """16-bit ADC over [-50, 150] um: measurements on the 3.05 nm grid, clipped to the range; the
    measurement error is the 1 nm noise plus the LSB/sqrt(12) quantisation."""
    prob = short(thesis, 0.5)
    io = IOChain.from_problem(prob)
    res = simulate(prob)  # static inverse of the benchmark reference, full chain
    y, x = res.y_m[0], res.x_m[0]
    lsb = io.adc_lsb_m
    assert lsb == pytest.approx(200e-6 / 2 ** 16)
    np.testing.assert_allclose(y / lsb, np.round(y / lsb), rtol=0, atol=1e-6)
    err = y - x
    expect = np.sqrt(io.noise_rms_m ** 2 + lsb ** 2 / 12)
    assert np.std(err) == pytest.approx(expect, rel=0.03)
    assert abs(np.mean(err)) < 0.1 * expect
    # noise alone, without the ADC: RMS as configured
    io_n = IOChain(noise_rms_m=5e-9)
    res_n = voltage_run(prob, 30.0 * np.ones(prob.time_s().size), io_n)
    e = res_n.y_m[0] - res_n.x_m[0]
    assert np.sqrt(np.mean(e ** 2)) == pytest.approx(5e-9, rel=0.03)
    # range clip: a position beyond 150 um reads 150 um
    io_r = dataclasses.replace(IOChain.from_problem(prob), delay_samples=0)
    res_r = voltage_run(prob, 100.0 * np.ones(3000), io_r)  # 100 V -> 180 um static
    assert res_r.x_m[0, -1] > 150e-6
    assert res_r.y_m[0].max() == pytest.approx(150e-6, abs=lsb)


def test_one_sample_delay_is_visible_in_the_output(thesis_short):
    u = np.full(20, 40.0)
    direct = voltage_run(thesis_short, u, IOChain.direct())
    delayed = voltage_run(thesis_short, u, dataclasses.replace(IOChain.direct(), delay_samples=1))
    x0, x1 = direct.x_m[0], delayed.x_m[0]
    assert x0[0] == 0.0 and x0[1] > 0.0          # row 1 already shows the voltage of row 0
    assert x1[0] == 0.0 and x1[1] == 0.0 and x1[2] > 0.0
    np.testing.assert_allclose(x1[1:], x0[:-1], rtol=1e-14, atol=0)  # shifted by one sample
    assert delayed.u_V[0, 0] == 0.0 and np.all(delayed.u_V[0, 1:] == 40.0)
    # the problem's own chain has one sample of delay as well
    assert IOChain.from_problem(thesis_short).delay_samples == 1


def test_ideal_chain_keeps_only_the_limits(thesis_short):
    io = IOChain.from_problem(thesis_short, ideal=True)
    assert io.dac_lsb_V is None and io.adc_lsb_m is None and io.noise_rms_m == 0
    assert io.delay_samples == 0 and io.u_min_V == -20.0 and io.u_max_V == 100.0
    res = voltage_run(thesis_short, np.linspace(0, 130, 50), io)
    assert res.u_V.max() == 100.0
    np.testing.assert_array_equal(res.y_m, res.x_m)


# -- result conventions ----------------------------------------------------------------------

def test_row_k_convention(thesis_short):
    """Row 0 is the initial state; row k + 1 is one plant step from row k under u_V[k]."""
    res = simulate(thesis_short)
    assert isinstance(res, SimResult)
    n = thesis_short.time_s().size
    assert res.t_s.shape == (n,) and res.x_m.shape == (1, n) and res.states.shape == (1, 4, n)
    np.testing.assert_array_equal(res.states[0, :, 0], 0.0)
    np.testing.assert_array_equal(res.x_m[0], res.states[0, 0])
    plant = thesis_short.plant()
    f = plant.functions(thesis_short.Ts_s, None, thesis_short.simulation.integrator)
    p = plant.param_vector()
    for k in (0, 1, 17, 250, n - 2):
        z_next = np.array(f["step"](res.states[0, :, k], res.u_V[0, k], res.u_V[0, k], p)).ravel()
        np.testing.assert_allclose(z_next, res.states[0, :, k + 1], rtol=1e-13, atol=1e-22)
    np.testing.assert_array_equal(res.r_m, thesis_short.reference_m(res.t_s))
    assert res.e_m.shape == (1, n)
    d = res.to_dict()
    assert d["controller"] == "static-inverse" and len(d["x_m"][0]) == n


def test_seeded_noise_is_reproducible(thesis_short):
    a = simulate(thesis_short, seed=1)
    b = simulate(thesis_short, seed=1)
    c = simulate(thesis_short, seed=2)
    np.testing.assert_array_equal(a.y_m, b.y_m)
    assert not np.array_equal(a.y_m, c.y_m)
    np.testing.assert_array_equal(a.x_m, c.x_m)  # open loop: noise does not reach the stage


def test_static_inverse_is_the_open_loop_voltage(thesis_short):
    ctrl = StaticInverse(control_context(thesis_short))
    res = simulate(thesis_short, ctrl, io=IOChain.direct())
    K, T = thesis_short.linear.K_N_per_m, thesis_short.linear.T_N_per_V
    np.testing.assert_allclose(res.u_V[0], np.clip(K * res.r_m / T, -20, 100), rtol=1e-14)


def test_closed_loop_run_shapes(thesis_short):
    io = IOChain.from_problem(thesis_short)
    ctrl = StaticInverse(control_context(thesis_short, io))
    loop = ClosedLoop(thesis_short.plant(), ctrl, io, thesis_short.Ts_s)
    assert loop.n_state == 4 + 0 + 1 + 1
    n = 30
    w, out = loop.run(np.full(n, 1e-5), np.zeros(n), np.zeros((2, n)),
                      thesis_short.plant().param_vector(), ctrl.param_vector())
    assert w.shape == (1, loop.n_state, n) and out.shape == (1, 4, n)


# -- the compiled loop -----------------------------------------------------------------------

def _loop_run(problem, jit, chunk=25, n=53):
    io = IOChain.from_problem(problem)
    ctrl = StaticInverse(control_context(problem, io))
    loop = ClosedLoop(problem.plant(), ctrl, io, problem.Ts_s, jit=jit, jit_chunk=chunk)
    t = np.arange(n) * problem.Ts_s
    rng = np.random.default_rng(0)
    w, out = loop.run(problem.reference_m(t), 1e-9 * rng.standard_normal(n),
                      rng.uniform(-0.5, 0.5, (2, n)), problem.plant().param_vector(),
                      ctrl.param_vector())
    return loop, w, out


def test_jit_loop_is_identical_to_the_interpreter(thesis_short):
    """The compiled C loop of run() gives the interpreter's numbers to the bit."""
    _, w0, out0 = _loop_run(thesis_short, jit=False)
    loop, w1, out1 = _loop_run(thesis_short, jit=True)
    assert loop.jit_error is None and loop.c_loop() is not None
    np.testing.assert_array_equal(out1, out0)
    np.testing.assert_array_equal(w1, w0)


def test_chunked_horizon_function_is_identical_to_the_interpreter(thesis_short):
    """horizon_function compiled in chunks of 7 periods over 53 samples (a partial last chunk,
    padded) against the interpreted horizon."""
    from studio.numerics.horizon import horizon

    io = IOChain.from_problem(thesis_short)
    ctrl = StaticInverse(control_context(thesis_short, io))
    loop = ClosedLoop(thesis_short.plant(), ctrl, io, thesis_short.Ts_s, jit=True, jit_chunk=7)
    n = 53
    t = np.arange(n) * thesis_short.Ts_s
    rng = np.random.default_rng(0)
    args = [loop.initial_state(), thesis_short.reference_m(t)[None, :],
            1e-9 * rng.standard_normal((1, n)), rng.uniform(-0.5, 0.5, (2, n)),
            thesis_short.plant().param_vector(), ctrl.param_vector()]
    got = loop.horizon_function(n)(*args)
    ref = horizon(loop.step_function(), n)(*args)
    assert loop.jit_error is None
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_jit_falls_back_to_the_interpreter(thesis_short, monkeypatch, tmp_path):
    import studio.numerics.compile as cc

    # a "compiler" that always fails, and an empty cache, so nothing compiled before is reused
    monkeypatch.setattr(cc, "compiler", lambda: "false")
    monkeypatch.setenv("STUDIO_CACHE_DIR", str(tmp_path))
    _, _, out0 = _loop_run(thesis_short, jit=False)
    loop, _, out1 = _loop_run(thesis_short, jit=True)
    assert loop.jit_error is not None and "compiling loop_step_loop with false failed" in loop.jit_error
    np.testing.assert_array_equal(out1, out0)


# -- converged by construction --------------------------------------------------------------------

def _independent_replay(problem, u_V, rtol=1e-11):
    """x(t_k) of the thesis stage driven by the held voltages ``u_V``, integrated with scipy's
    LSODA segment by segment.  The plant and second-order Dahl equations are written out again
    here on purpose (an independent cross-check of studio.models, not a second model)."""
    from scipy.integrate import solve_ivp

    lin, h = problem.linear, problem.hysteresis_params
    M, D, K, T = lin.M_kg, lin.D_Ns_per_m, lin.K_N_per_m, lin.T_N_per_V
    a1, a2, b1, b0 = h["a1_per_m"], h["a2_per_m2"], h["b1_N_per_m"], h["b0_N"]

    def rhs(_, z, u):
        x, v, q1, q2 = z
        s = np.sign(v)
        fh = b1 * q1 + s * b0 * q2
        return [v, (T * u - fh - D * v - K * x) / M, q2 * v, (s - a2 * q1 - s * a1 * q2) * v]

    z = np.zeros(4)
    x = np.empty(len(u_V))
    for k, u in enumerate(u_V):
        x[k] = z[0]
        sol = solve_ivp(rhs, (0.0, problem.Ts_s), z, method="LSODA", rtol=rtol, atol=1e-18,
                        args=(u,))
        z = sol.y[:, -1]
    return x


@pytest.mark.slow
def test_closed_loop_agrees_with_an_independent_converged_replay(thesis):
    """An IMC loop with sensor noise reverses direction hundreds of times a second; its true
    position must follow its applied voltage as a tight-tolerance integration of the plant
    does, within the 0.02 nm RMS the simulation promises (and that its own check reports)."""
    from studio.controllers.registry import build_controller

    problem = short(thesis, 0.6)  # through the first peak, where the velocity is small
    # lambda on its lower bound (Ts / 2), where tuning puts it: the loop amplifies the noise
    ctrl = build_controller(problem, "imc", {"lambda_s": 0.5 * problem.Ts_s}, filter_order=2)
    res = simulate(problem, ctrl)
    ref = _independent_replay(problem, res.u_V[0])
    reversals = int(np.sum(np.diff(np.sign(np.diff(ref))) != 0))
    assert reversals > 20  # the case this checks: reversals inside sampling periods
    dev = res.x_m[0] - ref
    rms = float(np.sqrt(np.mean(dev ** 2)))
    assert rms < 2e-11, rms
    acc = res.accuracy
    assert acc["converged"] and acc["rms_dx_m"] <= problem.simulation.tolerance_m
    # the run's own check measures what the independent one does (to 20 %: both references
    # agree to 1e-5 nm, the rest is the difference between ~1e-11 numbers)
    assert acc["rms_dx_m"] == pytest.approx(rms, rel=0.2, abs=2e-13)


def test_refinement_doubles_the_substeps_until_the_tolerance_is_met(thesis, monkeypatch):
    from studio.controllers.registry import build_controller

    problem = short(thesis, 0.05)
    strict = dataclasses.replace(problem, simulation=dataclasses.replace(
        problem.simulation, tolerance_m=1e-300, max_substeps=4))  # unreachable
    res = simulate(strict, build_controller(strict, "imc", filter_order=2))
    assert res.accuracy["substeps"] == 4 and not res.accuracy["converged"]
    loose = simulate(problem, build_controller(problem, "imc", filter_order=2))
    assert loose.accuracy["substeps"] == 1 and loose.accuracy["converged"]
    fixed = dataclasses.replace(strict, simulation=dataclasses.replace(strict.simulation,
                                                                      substeps=2))
    res = simulate(fixed, build_controller(fixed, "imc", filter_order=2))
    assert res.accuracy["substeps"] == 2  # a fixed number is checked, not refined
    off = simulate(problem, build_controller(problem, "imc", filter_order=2), converge=False)
    assert off.accuracy == {}


def test_coarse_rejection_makes_the_decisions_of_the_full_check(thesis, monkeypatch):
    """The quarter-fine replay that may reject a run early (studio.replay.clearly_inaccurate)
    is within a third of its smallest tolerance of the converged reference, says "inaccurate"
    only for a run the full check rejects, and leaves the refined result bit for bit what the
    full check alone gives."""
    import studio.replay as replay_mod
    import studio.simulate as sim_mod
    from studio.controllers.registry import build_controller

    problem = short(thesis, 1.0)  # one sub-step: ~7e-12 m RMS off, refined at tolerances below
    ctrl = build_controller(problem, "imc", {"lambda_s": 0.5 * problem.Ts_s}, filter_order=2)
    scen = problem.scenarios()[:3]
    plant = problem.truth_plant()
    pp = np.stack([plant.param_vector(s) for s in scen], axis=1)
    run = simulate(problem, ctrl, scenarios=scen, converge=False)
    n_ref = plant.reference_substeps(problem.Ts_s)
    fine = replay_mod.replay(plant, problem.Ts_s, run.u_V, pp, n_ref)
    coarse = replay_mod.replay(plant, problem.Ts_s, run.u_V, pp,
                               n_ref // replay_mod.COARSE_FRACTION)
    off = np.sqrt(np.mean((coarse - fine) ** 2, axis=1)).max()
    assert off < replay_mod.COARSE_MIN_TOLERANCE_M / 3
    full = replay_mod.accuracy_check(plant, problem.Ts_s, run, pp, 1)["rms_dx_m"]
    assert 0.3 * full >= replay_mod.COARSE_MIN_TOLERANCE_M  # the case this checks
    for tol in (0.3 * full, 0.45 * full, 0.55 * full, 2.0 * full):
        early = replay_mod.clearly_inaccurate(plant, problem.Ts_s, run, pp, tol)
        assert early == (full > 2 * tol) or abs(full - 2 * tol) < 0.05 * full
        assert not early or full > tol  # never rejects what the full check accepts
    assert not replay_mod.clearly_inaccurate(plant, problem.Ts_s, run, pp, 1e-13)  # too fine

    tight = dataclasses.replace(problem, simulation=dataclasses.replace(
        problem.simulation, tolerance_m=0.3 * full))
    calls = []
    real = sim_mod.clearly_inaccurate
    monkeypatch.setattr(sim_mod, "clearly_inaccurate",
                        lambda *a: calls.append(real(*a)) or calls[-1])
    fast = simulate(tight, ctrl, scenarios=scen)
    assert True in calls  # the shortcut was taken
    monkeypatch.setattr(sim_mod, "clearly_inaccurate", lambda *a: False)
    slow = simulate(tight, ctrl, scenarios=scen)
    assert fast.accuracy == slow.accuracy and fast.accuracy["substeps"] > 1
    assert np.array_equal(fast.x_m, slow.x_m) and np.array_equal(fast.u_V, slow.u_V)


def test_a_diverged_run_is_refused_naming_the_scenario_and_the_time():
    from studio.errors import SolverError

    t = np.arange(6) * 1e-3
    x = np.zeros((2, 6))
    x[1, 4:] = np.inf  # scenario 1 diverges from the fifth sample on
    u = np.zeros((2, 6))
    res = SimResult(t_s=t, r_m=np.zeros(6), x_m=x, y_m=x, u_V=u, u_cmd_V=u,
                    states=np.zeros((2, 4, 6)), scenarios=[{}, {"M_kg": 0.2}], controller="pid")
    res.scenario(0).require_finite("pid")  # the nominal scenario is fine
    with pytest.raises(SolverError, match=r"pid diverged in scenario 1 \({'M_kg': 0.2}\): the "
                                          r"position is not finite from t = 0.004 s on"):
        res.require_finite("pid")


def test_compiled_chunks_bounded_by_instructions_give_the_same_numbers(monkeypatch):
    """A step of many sub-steps is compiled in shorter chunks (bounded instruction count):
    the same steps grouped differently, so the same numbers to the bit."""
    import studio.numerics.horizon as sm
    from studio.controllers.open_loop import OpenLoopVoltage
    from studio.numerics.compile import compiler
    from studio.problem import load_problem
    from studio.simulate import ClosedLoop, IOChain, control_context, noise_sequences

    if compiler() is None:
        pytest.skip("no C compiler: the loop is interpreted, there are no chunks")
    p = load_problem("problems/scan.toml")
    io = IOChain.from_problem(p)
    ctrl = OpenLoopVoltage(control_context(p))
    t = np.arange(301) * p.Ts_s
    u = 30.0 + 10.0 * np.sin(2 * np.pi * 300.0 * t)
    noise, dither = noise_sequences(t.size, io, 7)
    pp, pc = p.truth_plant().param_vector(), ctrl.param_vector()
    outs, chunks = [], []
    for limit in (10 ** 9, 3000):
        monkeypatch.setattr(sm, "CHUNK_INSTRUCTIONS", limit)
        loop = ClosedLoop(p.truth_plant(), ctrl, io, p.Ts_s, substeps=2, jit=True, jit_chunk=7)
        _, out = loop.run(u, noise, dither, pp, pc)
        assert loop.jit_error is None
        outs.append(np.asarray(out))
        chunks.append(loop._chunk_steps(t.size))
    assert chunks[0] == 7 and chunks[1] == 3000 // loop.step_function().n_instructions() < 7
    assert np.array_equal(outs[0], outs[1])
