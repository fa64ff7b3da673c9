"""Internal model control: transfer functions against python-control, design checks, closed loop.

The references are python-control's own algebra (``c2d`` with ``'tustin'`` for ``Q`` and
``'zoh'`` for the model, ``feedback`` for the IMC loop) and its ``forced_response``; the
controllers are linearised by CasADi Jacobians of their step functions, so the test compares what
is simulated and exported with an independent construction of the same design.
"""

from __future__ import annotations

import math
from pathlib import Path

import casadi as ca
import control
import numpy as np
import pytest

from studio.controllers.base import ControlContext
from studio.controllers.imc import IMC, IMC2DOF, ModifiedIMC
from studio.errors import DesignError
from studio.models.plant import Plant
from studio.problem import load_problem
from studio.simulate import ClosedLoop, IOChain, control_context, noise_sequences, simulate

ROOT = Path(__file__).resolve().parents[2]
PROBLEM = load_problem(ROOT / "problems" / "thesis.toml")
LIN = PROBLEM.linear
M, D, K, T = LIN.M_kg, LIN.D_Ns_per_m, LIN.K_N_per_m, LIN.T_N_per_V
TS = PROBLEM.Ts_s
# voltage limits far away, for properties of the linear loop
WIDE = dict(u_min=-1e6, u_max=1e6)
FREQS_HZ = np.array([0.3, 3.0, 30.0, 300.0, 1000.0, 3000.0, 4900.0])


def context(delay=1, u_min=-20.0, u_max=100.0):
    return ControlContext(Ts_s=TS, u_min_V=u_min, u_max_V=u_max,
                          plant_params=PROBLEM.plant_params(), delay_samples=delay)


# -- independent references ---------------------------------------------------------------
# Everything stays in state space: python-control's c2d of a *transfer function* goes through
# ss2tf, whose numerator for this stage (coefficients ~1e-10 against a denominator ~1) loses
# about 8 digits by cancellation (DC gain off by 6e-8), too coarse for a 1e-8 comparison near
# the IMC's integrator.
def ref_q(lam, n, beta=None):
    """Q = f / Gm with python-control, Tustin-discretised."""
    den = np.array([1.0])
    for _ in range(n):
        den = np.polymul(den, [lam, 1.0])
    num = np.array([M, D, K])
    if beta is not None:
        num = np.polymul(num, [beta, 1.0])
    return control.c2d(control.ss(control.tf(num, T * den)), TS, "tustin")


def ref_model(delay):
    """ZOH model of the stage followed by ``delay`` samples."""
    g = control.c2d(control.ss(control.tf([T], [M, D, K])), TS, "zoh")
    if not delay:
        return g
    return g * control.ss(control.tf([1.0], [1.0] + [0.0] * delay, TS))


def freq(sys, f_hz):
    return np.array([complex(sys(np.exp(2j * np.pi * f * TS))) for f in f_hz])


def linearise(ctrl, state=None, r=0.0, y=0.0):
    """(A, B, C, D) of the step function at a point, inputs [r, y]."""
    f = ctrl.function()
    x = ca.SX.sym("x", ctrl.n_state)
    w = ca.SX.sym("w", 2)
    u, xn = f(x, w[0], w[1], ctrl.param_vector())
    J = ca.Function("J", [x, w], [ca.jacobian(xn, x), ca.jacobian(xn, w), ca.jacobian(u, x),
                                  ca.jacobian(u, w)])
    x0 = ctrl.init() if state is None else state
    return [np.array(m, float) for m in J(x0, [r, y])]


def ss_freq(abcd, col, f_hz):
    A, B, C, Dm = abcd
    out = []
    for f in f_hz:
        z = np.exp(2j * np.pi * f * TS)
        out.append((C @ np.linalg.solve(z * np.eye(A.shape[0]) - A, B[:, col]))[0] + Dm[0, col])
    return np.array(out)


def rel_err(a, b):
    return np.max(np.abs(a - b) / np.abs(b))


# -- transfer functions -------------------------------------------------------------------
@pytest.mark.parametrize("n,lam,delay", [(2, 1e-3, 1), (3, 3e-4, 1), (2, 2e-4, 0), (4, 1e-3, 2)])
def test_imc_transfer_function_matches_python_control(n, lam, delay):
    ctrl = IMC(context(delay), {"lambda_s": lam}, filter_order=n)
    abcd = linearise(ctrl)
    Qd, Gd = ref_q(lam, n), ref_model(delay)
    C_ref = control.feedback(Qd, Gd, sign=+1)  # Q / (1 - Q Gm): the classical equivalent
    ref = freq(C_ref, FREQS_HZ)
    assert rel_err(-ss_freq(abcd, 1, FREQS_HZ), ref) < 1e-8  # u / y = -C
    assert rel_err(ss_freq(abcd, 0, FREQS_HZ), ref) < 1e-8   # u / r = C


def test_slow_pole_filter_transfer_function_and_beta():
    lam, n = 5e-4, 3
    ctrl = IMC(context(1), {"lambda_s": lam}, filter_order=n, filter="slow-pole")
    beta = float(ctrl.beta_s(lam, n))
    ref = freq(control.feedback(ref_q(lam, n, beta), ref_model(1), sign=+1), FREQS_HZ)
    assert rel_err(-ss_freq(linearise(ctrl), 1, FREQS_HZ), ref) < 1e-8
    # beta is the continuous-time choice f(p_slow) = 1 corrected for hold and delay:
    # f(p_slow) = exp(-p_slow (d + 1/2) Ts) to first order
    p_slow = max(np.roots([M, D, K]).real)
    f = control.tf([beta, 1.0], np.polymul(np.polymul([lam, 1], [lam, 1]), [lam, 1]))
    assert complex(f(p_slow)).real == pytest.approx(math.exp(p_slow * 1.5 * TS), rel=1e-6)


def test_slow_pole_filter_removes_the_slow_tail_of_an_input_disturbance():
    """(1 - f) Gm keeps the stage's 0.1 s pole with the plain filter, not with the slow-pole one."""
    tail = {}
    for name, kw in {"lowpass": dict(filter_order=3), "slow-pole":
                     dict(filter_order=3, filter="slow-pole")}.items():
        ctrl = IMC(context(1), {"lambda_s": 5e-4}, **kw)
        A, B, C, Dm = linearise(ctrl)
        Cy = -control.ss(A, B[:, 1:], C, Dm[:, 1:], TS)
        P = control.ss(ref_model(1))
        Gdist = control.feedback(P, Cy)  # y response to a voltage step at the plant input
        t = np.arange(0, 0.3, TS)
        y = control.forced_response(Gdist, T=t, U=np.ones_like(t)).outputs
        tail[name] = np.max(np.abs(y[t > 0.02])) / np.max(np.abs(y))
    assert tail["lowpass"] > 0.3       # the 0.1 s pole: still 80 % of the peak at 20 ms
    assert tail["slow-pole"] < 1e-2


def test_imc2dof_transfer_functions():
    lr, ld, nr, nd = 1e-3, 3e-4, 3, 2
    ctrl = IMC2DOF(context(1), {"lambda_r_s": lr, "lambda_d_s": ld}, setpoint_order=nr,
                   disturbance_order=nd)
    abcd = linearise(ctrl)
    Qr, Qd, Gd = ref_q(lr, nr), ref_q(ld, nd), ref_model(1)
    # u = (Qr r - Qd y) / (1 - Qd Gm)
    ref_y = freq(-control.feedback(Qd, Gd, sign=+1), FREQS_HZ)
    ref_r = freq(Qr * control.feedback(1, Qd * Gd, sign=+1), FREQS_HZ)
    assert rel_err(ss_freq(abcd, 1, FREQS_HZ), ref_y) < 1e-8
    assert rel_err(ss_freq(abcd, 0, FREQS_HZ), ref_r) < 1e-8


@pytest.mark.parametrize("double", [True, False])
def test_modified_imc_is_the_thesis_structure(double):
    """C' = Q / (1 + Q Gm) inside the IMC loop, built literally with python-control."""
    lam, n = 1e-3, 2
    ctrl = ModifiedIMC(context(1), {"lambda_s": lam}, filter_order=n, double_reference=double)
    abcd = linearise(ctrl)
    Qd, Gd = ref_q(lam, n), ref_model(1)
    Cp = control.feedback(Qd, Gd)               # C' = C / (1 + C Gm), C = Q
    C_eq = control.feedback(Cp, Gd, sign=+1)    # the IMC loop around C'
    ref = freq(C_eq, FREQS_HZ)
    k = 2.0 if double else 1.0
    assert rel_err(-ss_freq(abcd, 1, FREQS_HZ), ref) < 1e-8
    assert rel_err(ss_freq(abcd, 0, FREQS_HZ), k * ref) < 1e-8
    # ... and it reduces to unity feedback with Q itself
    assert rel_err(ref, freq(Qd, FREQS_HZ)) < 1e-8


# -- design checks ------------------------------------------------------------------------
def test_first_order_filter_is_refused():
    for make in (lambda: IMC(context(), filter_order=1),
                 lambda: ModifiedIMC(context(), filter_order=1),
                 lambda: IMC2DOF(context(), setpoint_order=1),
                 lambda: IMC2DOF(context(), disturbance_order=1),
                 lambda: IMC(context(), filter_order=2, filter="slow-pole")):
        with pytest.raises(DesignError) as exc:
            make()
        msg = str(exc.value)
        assert "\n" not in msg and "improper" in msg


@pytest.mark.parametrize("n", [2, 3])
def test_orders_two_and_three_build(n):
    for ctrl in (IMC(context(1), filter_order=n), ModifiedIMC(context(1), filter_order=n),
                 IMC2DOF(context(1), setpoint_order=n, disturbance_order=n)):
        u, s = ctrl.step(ctrl.init(), 1e-6, 0.0)
        assert math.isfinite(u) and s.shape == (ctrl.n_state,)
        assert set(ctrl.tunable()) == set(ctrl.param_names)
        lo, hi = ctrl.tunable()[ctrl.param_names[0]]
        assert 0 < lo < ctrl.param_vector()[0] < hi


def test_saturated_voltage_drives_the_internal_model():
    """Anti-windup: with the output clipped, the model state moves with the applied voltage."""
    ctrl = IMC(context(0, u_min=-1.0, u_max=1.0), {"lambda_s": 1e-3})
    s = ctrl.init()
    for _ in range(50):
        u, s = ctrl.step(s, 100e-6, 0.0)  # asks ~56 V, gets 1 V
    assert u == pytest.approx(1.0)
    # the internal model equals the ZOH response of the stage to the clipped 1 V held 50 samples
    t = np.arange(51) * TS
    x_ref = control.forced_response(ref_model(0), T=t, U=np.ones(51)).outputs[-1]
    n = ctrl.filter_order
    assert s[n] == pytest.approx(x_ref, rel=1e-9)


# -- gradients ----------------------------------------------------------------------------
# (wide limits: the clip's slope, 0 or 1, has nothing to do with lambda)
@pytest.mark.parametrize("make", [
    lambda: IMC(context(1, **WIDE), filter_order=3),
    lambda: IMC(context(1, **WIDE), filter_order=3, filter="slow-pole"),
    lambda: IMC2DOF(context(1, **WIDE), disturbance_order=3, disturbance_filter="slow-pole"),
    lambda: ModifiedIMC(context(1, **WIDE)),
])
def test_gradient_wrt_lambda_matches_finite_differences(make):
    ctrl = make()
    rng = np.random.default_rng(3)
    # a state away from zero: filter sections in V, internal model 20 um and 0.1 mm/s
    s0 = rng.normal(size=ctrl.n_state)
    if not isinstance(ctrl, ModifiedIMC):  # the others end with the model and its delay line
        n_q = ctrl.n_state - 2 - ctrl.context.delay_samples
        s0[n_q:n_q + 2] = [20e-6, 1e-4]
    r0, y0 = 30e-6, 29e-6
    f = ctrl.function()
    p = ca.SX.sym("p", len(ctrl.param_names))
    out = ca.vertcat(*f(s0, r0, y0, p))
    J = ca.Function("J", [p], [ca.jacobian(out, p)])
    p0 = ctrl.param_vector() * np.linspace(0.7, 1.3, len(ctrl.param_names))
    jac = np.array(J(p0))
    for i in range(len(p0)):
        h = 1e-6 * p0[i]
        pp, pm = p0.copy(), p0.copy()
        pp[i] += h
        pm[i] -= h
        num = (np.array(ca.vertcat(*f(s0, r0, y0, pp))).ravel()
               - np.array(ca.vertcat(*f(s0, r0, y0, pm))).ravel()) / (2 * h)
        scale = np.max(np.abs(num))
        assert scale > 0
        assert np.max(np.abs(jac[:, i] - num)) < 1e-6 * scale


# -- closed loop --------------------------------------------------------------------------
def linear_loop(ctrl, io):
    return ClosedLoop(Plant(LIN, None), ctrl, io, TS)


def test_imc_on_the_linear_plant_is_the_filter_and_error_falls_with_lambda():
    """Ideal chain, no hysteresis: y = Q Gm r exactly (python-control), error ~ lambda."""
    io = IOChain.from_problem(PROBLEM, ideal=True)
    ctrl = IMC(control_context(PROBLEM, io), filter_order=2)
    t = PROBLEM.time_s()[:10001]
    r = PROBLEM.reference_m(t)
    noise, dither = noise_sequences(len(t), io, 0)
    loop = linear_loop(ctrl, io)
    rms = []
    for lam in (3e-3, 1e-3, 3e-4):
        _, out = loop.run(r, noise, dither, loop.plant.param_vector(), [lam])
        x = out[0, 0]
        y_ref = control.forced_response(ref_q(lam, 2) * ref_model(0), T=t, U=r).outputs
        # RK4 against the exact ZOH model: far below a picometre
        assert np.max(np.abs(x - y_ref)) < 1e-12
        rms.append(np.sqrt(np.mean((r - x) ** 2)))
    print("IMC n=2 on the linear plant, RMS error (m) for lambda 3e-3, 1e-3, 3e-4 s:", rms)
    assert rms[0] > rms[1] > rms[2]
    # a ramp-like reference lags by about n lambda: the error scales with lambda
    assert rms[0] / rms[2] > 5


def sine_fit(t, y, f_hz):
    A = np.column_stack([np.ones_like(t), np.sin(2 * np.pi * f_hz * t), np.cos(2 * np.pi * f_hz * t)])
    c = np.linalg.lstsq(A, y, rcond=None)[0]
    return c[0], math.hypot(c[1], c[2])


@pytest.mark.parametrize("double", [False, True])
def test_modified_imc_halves_the_reference_with_a_perfect_model(double):
    io = IOChain.direct()
    ctrl = ModifiedIMC(context(0, **WIDE), {"lambda_s": 3e-4}, double_reference=double)
    t = np.arange(0, 2.0, TS)
    r = 50e-6 + 40e-6 * np.sin(2 * np.pi * 0.5 * t)
    res = simulate(PROBLEM, ctrl, io=io, plant=Plant(LIN, None), r_ctrl=r, t_s=t)
    late = t >= 1.0
    dc, amp = sine_fit(t[late], res.x_m[0][late], 0.5)
    k = 1.0 if double else 0.5
    assert dc / 50e-6 == pytest.approx(k, rel=1e-6)     # exact at DC: L(1) = Q(1) Gm(1) = 1
    assert amp / 40e-6 == pytest.approx(k, rel=1e-5)    # |f / (1 + f)| - 1/2 is O((w lambda)^2)


def test_modified_imc_gain_error_under_model_mismatch():
    """The doubled reference turns a DC model error delta into ~delta/2 of tracking error."""
    io = IOChain.direct()
    ctx = context(0, **WIDE)  # a linear property: no clipping of the step's first voltages
    t = np.arange(0, 1.5, TS)
    r = np.full_like(t, 50e-6)
    plant = Plant(LIN, None)
    stiff = {"K_N_per_m": 1.02 * K}
    late = t >= 1.0
    mimc = simulate(PROBLEM, ModifiedIMC(ctx, {"lambda_s": 3e-4}), io=io, plant=plant, r_ctrl=r,
                    t_s=t, scenarios=[stiff])
    imc = simulate(PROBLEM, IMC(ctx, {"lambda_s": 3e-4}), io=io, plant=plant, r_ctrl=r, t_s=t,
                   scenarios=[stiff])
    delta = 1 / 1.02 - 1.0  # G(0) / Gm(0) - 1
    predicted = 2 * (1 + delta) / (2 + delta)
    assert np.mean(mimc.x_m[0][late]) / 50e-6 == pytest.approx(predicted, rel=1e-6)
    assert abs(np.mean(imc.x_m[0][late]) / 50e-6 - 1.0) < 1e-6  # the IMC's integral action


# -- the benchmark with the feedforward ---------------------------------------------------
def test_feedforward_plus_imc_on_the_thesis_problem():
    ff_mod = pytest.importorskip("studio.controllers.feedforward")
    ctx = control_context(PROBLEM)
    io = IOChain.from_problem(PROBLEM)
    plant = PROBLEM.plant()
    t = PROBLEM.time_s()
    r = PROBLEM.reference_m(t)
    noise, dither = noise_sequences(len(t), io, PROBLEM.seed)
    # nominal and the corner where the feedforward alone is worst (all of M, D, K at -2 %)
    corner = {k: 0.98 * v for k, v in LIN.as_dict().items() if k != "T_N_per_V"}
    cases = {"nominal": {}, "M,D,K -2%": corner}
    ctrl = IMC(ctx, feedforward=ff_mod.FeedForward(ctx), filter_order=2)
    P = ctrl.preview_samples
    rc = PROBLEM.reference_m(t + P * TS)
    loop = ClosedLoop(plant, ctrl, io, TS)
    rms = {}
    for lam in (1e-3, 3e-4, 1e-4):
        for name, sc in cases.items():
            _, out = loop.run(rc, noise, dither, plant.param_vector(sc),
                              ctrl.param_vector({"lambda_s": lam}))
            rms[lam, name] = float(np.sqrt(np.mean((r - out[0, 0]) ** 2)))
    print("\nfeedforward + IMC (n=2), 10 s thesis benchmark, RMS error (m):")
    for (lam, name), v in rms.items():
        print(f"  lambda {lam:.0e} s  {name:10s}  {v:.3e}")
    # loose: nanometre level on the nominal plant, and far below the feedforward's ~1.4 um
    # under the -2 % corner (the thesis' table: 1.8 um for feedforward, 0.4 um for IMC)
    assert all(v < 2e-8 for v in rms.values())
